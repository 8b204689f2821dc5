//! A small harness: run the binary, get fresh scratch directories, compare trees.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Runs `bevpilot` with `args` in the scratch root.
pub fn bevpilot(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bevpilot"))
        .args(args)
        .current_dir(scratch_root())
        .output()
        .expect("bevpilot runs")
}

/// Runs `bevpilot` and asserts it succeeded; returns stdout.
pub fn ok(args: &[&str]) -> String {
    let out = bevpilot(args);
    assert!(
        out.status.success(),
        "bevpilot {args:?} failed\nstdout: {}\nstderr: {}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Runs `bevpilot`, asserts it failed; returns stderr.
pub fn fails(args: &[&str]) -> String {
    let out = bevpilot(args);
    assert!(!out.status.success(), "bevpilot {args:?} should have failed");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Asserts `out` contains every one of `parts`, naming the first missing one.
pub fn assert_contains_all(out: &str, parts: &[&str]) {
    for part in parts {
        assert!(out.contains(part), "missing `{part}` in\n{out}");
    }
}

fn scratch_root() -> PathBuf {
    let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("e2e");
    std::fs::create_dir_all(&root).expect("scratch root");
    root
}

/// A fresh, empty directory whose name starts with `name` (as a string for
/// command lines), kept after the test for inspection.
pub fn scratch(name: &str) -> String {
    let dir = tempfile::Builder::new()
        .prefix(&format!("{name}-"))
        .tempdir_in(scratch_root())
        .expect("scratch dir")
        .keep();
    dir.to_string_lossy().into_owned()
}

/// Every file under `dir` with its bytes, by relative path; the stage
/// record (`stage.json`, how the directory was made) is not content.
pub fn tree(dir: &str) -> Vec<(String, Vec<u8>)> {
    fn walk(base: &Path, dir: &Path, out: &mut Vec<(String, Vec<u8>)>) {
        for e in std::fs::read_dir(dir).expect("readable dir").flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(base, &p, out);
            } else if e.file_name() != "stage.json" {
                let rel = p.strip_prefix(base).expect("under base").to_string_lossy().into_owned();
                out.push((rel, std::fs::read(&p).expect("readable file")));
            }
        }
    }
    let mut out = Vec::new();
    walk(Path::new(dir), Path::new(dir), &mut out);
    out.sort();
    out
}

/// Asserts two dataset trees are byte-identical, naming the first difference.
pub fn assert_same_tree(a: &str, b: &str) {
    let (ta, tb) = (tree(a), tree(b));
    let names = |t: &[(String, Vec<u8>)]| t.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(&ta), names(&tb), "file lists differ between {a} and {b}");
    for ((name, x), (_, y)) in ta.iter().zip(&tb) {
        assert!(x == y, "{name} differs between {a} and {b}");
    }
}
