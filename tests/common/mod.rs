//! Helpers shared by the integration tests: fixture paths and running the CLI.
#![allow(dead_code)] // each test binary uses its own subset

use std::path::{Path, PathBuf};
use std::process::Command;

/// `tests/fixtures/<rel>`.
pub fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

/// `assets/<rel>`.
pub fn asset(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("assets")
        .join(rel)
}

/// Run the `edmpose` binary.
pub fn edmpose(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_edmpose"))
        .args(args)
        .output()
        .unwrap()
}

/// Run the CLI, expect success, and parse stdout as exactly one JSON object.
pub fn ok_json(args: &[&str]) -> serde_json::Value {
    let out = edmpose(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("stdout is exactly one JSON object")
}
