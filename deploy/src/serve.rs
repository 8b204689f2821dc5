//! `deploy serve`: the agent behind a line protocol, on stdin/stdout or TCP.
//!
//! Each request is one JSON object on one line; each gets one JSON line
//! back. A connection (or the stdin stream) is one drive: the tracker keeps
//! its tracks from request to request until a request says `"reset": true`.
//!
//! Request fields:
//! - `image_png_base64` (the camera frame as base64 PNG) or `image_path`;
//! - `t`: time [s] (the tracker's clock);
//! - `ego`: the ego state (`speed`, `set_speed`, `accel`, `lateral_offset`,
//!   `lane`, `heading` [deg, relative to the road], `x`, `y`, `psi` [deg],
//!   `s`, `d`);
//! - `road`: the road's geometry (`lanes`, `lane_width`, `segments`, `dash`),
//!   as in `episodes.jsonl`;
//! - `task`: `"keep_lane"`, `"follow"`, `{"change_lane": {"to": 2}}` or
//!   `{"overtake": {"back_to": 0}}`;
//! - optional `id` (echoed) and `reset`.
//!
//! Response: `{"id", "command": {"target_speed", "steer"}, "maneuver",
//! "reason", "answer", "intervened", "intervention": {"held_lane", "braked"},
//! "times": {...}}`, or `{"id", "error": "..."}` for a
//! request that cannot be served (the server keeps serving).

use std::io::{BufRead, Write};

use base64::Engine as _;
use dataset_gen::schema::{EgoState, RoadInfo};
use dataset_gen::sim::{Road, Task};
use serde::Deserialize;
use serde_json::json;

use crate::agent::{Agent, Observation};
use crate::error::{Error, Result};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Request {
    #[serde(default)]
    id: serde_json::Value,
    #[serde(default)]
    reset: bool,
    image_png_base64: Option<String>,
    image_path: Option<String>,
    t: f64,
    ego: EgoState,
    road: Road,
    task: Task,
}

fn image(r: &Request) -> Result<image::RgbImage> {
    let bytes = match (&r.image_png_base64, &r.image_path) {
        (Some(b), None) => base64::engine::general_purpose::STANDARD
            .decode(b)
            .map_err(|e| Error::Invalid(format!("image_png_base64: not base64 ({e})")))?,
        (None, Some(p)) => std::fs::read(p).map_err(|e| Error::Invalid(format!("image_path {p}: {e}")))?,
        _ => {
            return Err(Error::Invalid(
                "give exactly one of image_png_base64 and image_path".into(),
            ))
        }
    };
    Ok(image::load_from_memory(&bytes)
        .map_err(|e| Error::Invalid(format!("image: not a readable PNG ({e})")))?
        .to_rgb8())
}

/// One request line in, one response line out (never a panic).
pub fn handle(agent: &mut Agent, line: &str) -> String {
    let id = serde_json::from_str::<serde_json::Value>(line)
        .ok()
        .and_then(|v| v.get("id").cloned())
        .unwrap_or(serde_json::Value::Null);
    let answer = (|| -> Result<serde_json::Value> {
        let req: Request = serde_path_to_error::deserialize(&mut serde_json::Deserializer::from_str(line))
            .map_err(|e| Error::Invalid(format!("request: field `{}`: {}", e.path(), e.inner())))?;
        if req.road.segments.is_empty() || req.road.lanes == 0 {
            return Err(Error::Invalid("road: needs at least one lane and one segment".into()));
        }
        if req.reset {
            agent.reset();
        }
        let img = image(&req)?;
        let (_, curvature) = req.road.heading_curvature(req.ego.s);
        let road_info = RoadInfo {
            lanes: req.road.lanes,
            lane_width: req.road.lane_width,
            curvature,
        };
        let d = agent.act(&Observation {
            t: req.t,
            image: Some(&img),
            ego: &req.ego,
            road: &req.road,
            road_info: &road_info,
            task: req.task,
            truth: &[],
        })?;
        Ok(json!({
            "id": req.id,
            "command": {"target_speed": d.command.target_speed, "steer": d.command.steer},
            "maneuver": d.maneuver,
            "reason": d.reason.text(),
            "answer": d.answer,
            "intervened": d.intervention.any(),
            "intervention": d.intervention,
            "times": d.times,
        }))
    })();
    match answer {
        Ok(v) => v.to_string(),
        Err(e) => json!({"id": id, "error": e.to_string()}).to_string(),
    }
}

/// Serves the lines of `input` until it ends.
pub fn serve(agent: &mut Agent, input: impl BufRead, mut output: impl Write) -> Result<usize> {
    let mut n = 0;
    for line in input.lines() {
        let line = line.map_err(|e| Error::Invalid(format!("reading a request: {e}")))?;
        if line.trim().is_empty() {
            continue;
        }
        writeln!(output, "{}", handle(agent, &line))
            .and_then(|_| output.flush())
            .map_err(|e| Error::Invalid(format!("writing a response: {e}")))?;
        n += 1;
    }
    Ok(n)
}

/// Serves TCP connections on `addr`, one at a time, each a drive of its own.
pub fn serve_tcp(agent: &mut Agent, addr: &str, on_listen: impl FnOnce(std::net::SocketAddr)) -> Result<()> {
    let listener = std::net::TcpListener::bind(addr).map_err(|e| Error::Invalid(format!("{addr}: {e}")))?;
    on_listen(
        listener
            .local_addr()
            .map_err(|e| Error::Invalid(format!("{addr}: {e}")))?,
    );
    for stream in listener.incoming() {
        let Ok(stream) = stream else { continue };
        agent.reset();
        let Ok(reader) = stream.try_clone() else { continue };
        // A client that hangs up ends its drive, not the server.
        let _ = serve(agent, std::io::BufReader::new(reader), stream);
    }
    Ok(())
}
