//! The dependency direction of ARCHITECTURE.md, checked from the crates' manifests: robot
//! model at the bottom, everything else pointing down, no cycles.

use std::path::Path;

/// Each crate and the internal crates it may depend on.
const ALLOWED: &[(&str, &[&str])] = &[
    ("edmpose-robot", &[]),
    ("edmpose-dataset", &[]),
    ("edmpose-geometry", &["edmpose-robot"]),
    ("edmpose-render", &["edmpose-robot", "edmpose-geometry"]),
    ("edmpose-regress", &["edmpose-robot", "edmpose-geometry"]),
    (
        "edmpose-refine",
        &[
            "edmpose-robot",
            "edmpose-geometry",
            "edmpose-render",
            "edmpose-regress",
        ],
    ),
];

#[test]
fn internal_dependencies_point_down() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut seen = 0;
    for entry in std::fs::read_dir(root.join("crates")).unwrap() {
        let dir = entry.unwrap().path();
        let name = dir.file_name().unwrap().to_str().unwrap().to_string();
        let manifest = std::fs::read_to_string(dir.join("Cargo.toml")).unwrap();
        let allowed = ALLOWED
            .iter()
            .find(|(c, _)| *c == name)
            .unwrap_or_else(|| panic!("crate {name} is missing from ARCHITECTURE's table"))
            .1;
        // Only [dependencies] count; dev-dependencies may reach further for tests.
        let deps = manifest
            .split("[dependencies]")
            .nth(1)
            .unwrap_or("")
            .split("\n[")
            .next()
            .unwrap_or("");
        for line in deps.lines() {
            let dep = line.split(['=', '.', ' ']).next().unwrap_or("").trim();
            if dep.starts_with("edmpose") {
                assert!(allowed.contains(&dep), "{name} must not depend on {dep}");
            }
        }
        let doc = std::fs::read_to_string(root.join("ARCHITECTURE.md")).unwrap();
        assert!(
            doc.contains(&format!("`{name}`")),
            "ARCHITECTURE.md does not list {name}"
        );
        seen += 1;
    }
    assert_eq!(seen, ALLOWED.len());
}
