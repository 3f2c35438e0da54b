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

/// Run the CLI and expect success (the failure shows its stderr).
pub fn run_ok(args: &[&str]) -> std::process::Output {
    let out = edmpose(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Run the CLI, expect success, and parse stdout as exactly one JSON object.
pub fn ok_json(args: &[&str]) -> serde_json::Value {
    let out = run_ok(args);
    serde_json::from_slice(&out.stdout).expect("stdout is exactly one JSON object")
}

/// A global allocator that forwards to the system allocator and calls its function on every
/// allocation (not on frees): the allocation tests count with it.
pub struct Counting(pub fn());

// SAFETY: forwards to the system allocator unchanged; only calls the counter first.
unsafe impl std::alloc::GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        (self.0)();
        // SAFETY: the caller's contract is the system allocator's.
        unsafe { std::alloc::System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        (self.0)();
        // SAFETY: as above.
        unsafe { std::alloc::System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        // SAFETY: as above.
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new_size: usize) -> *mut u8 {
        (self.0)();
        // SAFETY: as above.
        unsafe { std::alloc::System.realloc(ptr, layout, new_size) }
    }
}
