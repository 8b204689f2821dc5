//! `bevpilot deploy ...`: package, verify, run, eval, merge, serve.

use anyhow::{anyhow, bail, Context, Result};
use bevpilot_core::Preset;
use dataset_gen::sim::{Episode, EpisodeSpec, ScenarioConfig, ScenarioKind};
use deploy::agent::Safety;
use deploy::bundle::{self, Bundle};
use deploy::closed_loop::{Latency, LoopConfig};
use deploy::stage::{EvalOptions, EvalStage, PackageStage};
use deploy::{Agent, Method};

use crate::cli::values::{all_or, CommitSteer};
use crate::cli::{DecodingArgs, DeployAction};

/// `opts` with the decoding flags over it: the one place they become the
/// agent's settings, for `deploy run` (`EvalOptions::settings`) and for the
/// evaluation's remembered options alike.
fn with_decoding(opts: EvalOptions, d: &DecodingArgs) -> EvalOptions {
    EvalOptions {
        speed_decoding: d.speed_decoding.into(),
        speed_gain: (d.speed_gain != 1.0).then_some(d.speed_gain),
        commit_s: d.commit_s,
        commit_steer: d.commit_steer.map(CommitSteer::by_reference),
        commit_abort: d.no_commit_abort.then_some(false),
        no_lane_mask: d.no_lane_mask,
        ..opts
    }
}

fn latency(s: &str) -> Result<Latency> {
    s.parse::<Latency>().map_err(|e| anyhow!(e))
}

pub fn command(action: DeployAction) -> Result<()> {
    match action {
        DeployAction::Package { run, out } => {
            let mut stage = PackageStage::in_run(&super::run_dir(&run));
            if let Some(o) = out {
                stage.out = o;
            }
            super::stage(&stage, false)
        }
        DeployAction::Verify { dir } => {
            let n = bundle::verify(&dir).with_context(|| format!("verifying the bundle {}", dir.display()))?;
            println!("verify: {} ok ({n} files)", dir.display());
            Ok(())
        }
        DeployAction::Run {
            bundle,
            scenario,
            density,
            weather,
            seed,
            method,
            fp32,
            latency: lat,
            safety,
            decoding,
            duration,
            preset,
            out,
            trace,
        } => {
            let b = Bundle::open(&bundle).with_context(|| format!("opening the bundle {}", bundle.display()))?;
            let method: Method = method.into();
            let mut agent = Agent::load_method(&b, method, fp32.as_deref(), 0)?;
            agent.safety = safety.then(Safety::default);
            agent.configure(with_decoding(EvalOptions::default(), &decoding).settings());
            let kind: ScenarioKind = scenario.into();
            let duration = duration.unwrap_or(if kind == ScenarioKind::CarFollowing { 30.0 } else { 40.0 });
            let preset: Preset = preset.into();
            let scenario_cfg = ScenarioConfig {
                duration_s: duration,
                ..dataset_gen::DatasetConfig::preset(preset).sim
            };
            let spec = EpisodeSpec {
                index: 0,
                seed,
                kind,
                density: density.into(),
            };
            let cam = &b.camera;
            let view = cam.camera.view();
            let mut ep = Episode::new(&scenario_cfg, spec, view, cam.filter_mode);
            let cfg = LoopConfig {
                latency: latency(&lat)?,
                period_s: 0.1,
                duration_s: duration,
            };
            let rec = deploy::picture::drive_recorded(
                &mut ep,
                &mut agent,
                &cam.camera,
                weather.into(),
                deploy::eval::render_seed(seed),
                &cfg,
                1,
            )?;
            if let Some(path) = &trace {
                deploy::picture::write_trace(&rec.trace, path)
                    .with_context(|| format!("writing the trace {}", path.display()))?;
                println!("wrote {} ({} decisions)", path.display(), rec.trace.len());
            }
            let (log, frames) = (rec.log, rec.frames);
            let m = deploy::metrics::episode_metrics(kind, &log);
            if frames.is_empty() {
                bail!(
                    "{}: the privileged expert draws no camera frames; pick another --method",
                    method.name()
                );
            }
            let n = frames.len();
            deploy::picture::write(frames, 10, &out)?;
            println!(
                "wrote {} ({n} frames); {}: success {}, failure {:?}, progress {:.0} m, jerk {:.2} m/s^3, lane RMS {} m, {:.1} decisions/s",
                out.display(),
                method.name(),
                m.success,
                m.failure,
                m.progress_m,
                m.avg_jerk_mps3,
                m.lane_rms_m.map_or("-".into(), |x| format!("{x:.3}")),
                m.decision_hz
            );
            Ok(())
        }
        DeployAction::Eval {
            run,
            bundle,
            tasks,
            methods,
            all_methods,
            safety,
            decoding,
            latency: lat,
            weather,
            groups,
            trials,
            seed,
            threads,
            shard,
            out,
            fresh,
        } => {
            let opts = EvalOptions {
                methods: if all_methods {
                    Some(Method::ALL.to_vec())
                } else if methods.is_empty() {
                    None
                } else {
                    Some(all_or(&methods, &Method::ALL))
                },
                tasks: (!tasks.is_empty()).then(|| all_or(&tasks, &ScenarioKind::ALL)),
                safety,
                latency: lat.as_deref().map(latency).transpose()?,
                weather: weather.map(Into::into),
                groups,
                trials,
                seed,
                bundle,
                threads,
                ..Default::default()
            };
            let opts = with_decoding(opts, &decoding);
            let stage = EvalStage::new(super::run_dir(&run), run.preset.into(), opts);
            match (shard, out) {
                (Some(s), Some(file)) => {
                    let r = stage.evaluate(Some(s), true)?;
                    bevpilot_core::io::write_atomic(&file, &serde_json::to_vec(&r)?)?;
                    println!(
                        "deploy eval: shard {}/{}: {} episodes -> {}",
                        s.index,
                        s.count,
                        r.episodes.len(),
                        file.display()
                    );
                    Ok(())
                }
                _ => super::stage(&stage, fresh),
            }
        }
        DeployAction::Merge { shards, out } => {
            let parts = shards
                .iter()
                .map(|p| -> Result<deploy::eval::EvalReport> {
                    let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
                    serde_json::from_slice(&bytes).with_context(|| format!("{}: not an evaluation shard", p.display()))
                })
                .collect::<Result<Vec<_>>>()?;
            let r = deploy::eval::merge(&parts)?;
            let path = deploy::eval::write(&r, &out)?;
            println!(
                "merged {} shards: {} episodes -> {}",
                parts.len(),
                r.episodes.len(),
                path.display()
            );
            Ok(())
        }
        DeployAction::Serve { bundle, listen, safety } => {
            let mut agent =
                Agent::load(&bundle).with_context(|| format!("loading the agent in {}", bundle.display()))?;
            agent.safety = safety.then(Safety::default);
            match listen {
                Some(addr) => {
                    deploy::serve::serve_tcp(&mut agent, &addr, |a| eprintln!("deploy serve: listening on {a}"))?
                }
                None => {
                    let stdin = std::io::stdin();
                    deploy::serve::serve(&mut agent, stdin.lock(), std::io::stdout())?;
                }
            }
            Ok(())
        }
    }
}
