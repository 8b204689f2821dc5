//! `dataset-gen verify`: hashes, schema, image sizes and label geometry.

use std::collections::{BTreeSet, HashSet};
use std::path::Path;

use crate::dataset::{Manifest, EPISODES, LABELS, LOG_LABELS, MANIFEST};
use crate::error::Result;
use crate::io::sha256_file;
use crate::labels::label_in_view;
use crate::schema::{EpisodeRecord, FrameRecord, FORMAT_VERSION};

/// Outcome of a verification: every problem found, each naming its file.
#[derive(Debug, Default)]
pub struct Report {
    pub problems: Vec<String>,
    pub files_checked: usize,
    pub records_checked: usize,
}

impl Report {
    pub fn ok(&self) -> bool {
        self.problems.is_empty()
    }
}

/// Checks a dataset directory. Only an unreadable manifest is an error; all
/// other findings go into the report.
pub fn verify(dir: &Path) -> Result<Report> {
    let m = Manifest::load(dir)?;
    let mut r = Report::default();
    if m.format_version != FORMAT_VERSION {
        r.problems.push(format!(
            "{MANIFEST}: format_version {} (this build reads {FORMAT_VERSION})",
            m.format_version
        ));
    }
    for (rel, want) in &m.files {
        let path = dir.join(rel);
        match sha256_file(&path) {
            Err(_) => r.problems.push(format!("{rel}: missing")),
            Ok(got) if &got != want => r
                .problems
                .push(format!("{rel}: content changed (sha256 {got}, manifest says {want})")),
            Ok(_) => {}
        }
        r.files_checked += 1;
    }
    for sub in ["frames", "logs/frames"] {
        if let Ok(entries) = std::fs::read_dir(dir.join(sub)) {
            let mut extra: BTreeSet<String> = BTreeSet::new();
            for e in entries.flatten() {
                let rel = format!("{sub}/{}", e.file_name().to_string_lossy());
                if !m.files.contains_key(&rel) {
                    extra.insert(rel);
                }
            }
            r.problems
                .extend(extra.into_iter().map(|f| format!("{f}: not listed in {MANIFEST}")));
        }
    }
    let view = m.config.camera.view();
    let (w, h) = (m.camera.width_px, m.camera.height_px);
    let mut check_labels = |name: &str, prefix: &str| -> usize {
        let path = dir.join(name);
        let Ok(text) = std::fs::read_to_string(&path) else {
            r.problems.push(format!("{name}: missing"));
            return 0;
        };
        let mut frames = HashSet::new();
        let mut n = 0;
        for (i, line) in text.lines().enumerate() {
            let rec: FrameRecord = match serde_json::from_str(line) {
                Ok(rec) => rec,
                Err(e) => {
                    r.problems.push(format!("{name}: line {}: {e}", i + 1));
                    continue;
                }
            };
            n += 1;
            if !frames.insert(rec.frame) {
                r.problems
                    .push(format!("{name}: line {}: frame {} appears twice", i + 1, rec.frame));
            }
            let rel = format!("{prefix}{}", rec.image);
            if !m.files.contains_key(&rel) {
                r.problems
                    .push(format!("{name}: line {}: image {rel} is not in the dataset", i + 1));
            } else {
                match image::image_dimensions(dir.join(&rel)) {
                    Ok(d) if d == (w, h) => {}
                    Ok(d) => r
                        .problems
                        .push(format!("{rel}: size {}x{}, camera says {w}x{h}", d.0, d.1)),
                    Err(e) => r.problems.push(format!("{rel}: unreadable image ({e})")),
                }
            }
            for o in &rec.objects {
                if !label_in_view(o, &view, m.config.filter_mode) {
                    r.problems.push(format!(
                        "{name}: line {}: object {} at ({}, {}) is outside the view for filter mode {:?}",
                        i + 1,
                        o.id,
                        o.x,
                        o.y,
                        m.config.filter_mode
                    ));
                }
            }
        }
        n
    };
    let frames = check_labels(LABELS, "");
    let logs = if m.config.logs {
        check_labels(LOG_LABELS, "logs/")
    } else {
        0
    };
    r.records_checked = frames + logs;
    if frames != m.counts.frames {
        r.problems.push(format!(
            "{LABELS}: {frames} records, manifest counts {}",
            m.counts.frames
        ));
    }
    if logs != m.counts.log_steps {
        r.problems.push(format!(
            "{LOG_LABELS}: {logs} records, manifest counts {}",
            m.counts.log_steps
        ));
    }
    match bevpilot_core::io::read_jsonl::<EpisodeRecord>(&dir.join(EPISODES)) {
        Ok(eps) if eps.len() == m.counts.episodes => {}
        Ok(eps) => r.problems.push(format!(
            "{EPISODES}: {} records, manifest counts {}",
            eps.len(),
            m.counts.episodes
        )),
        Err(e) => r.problems.push(e.to_string()),
    }
    Ok(r)
}
