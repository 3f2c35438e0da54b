//! The dependency direction of ARCHITECTURE.md, checked from the crates' manifests: robot
//! model at the bottom, everything else pointing down, no cycles; and the library a
//! controller links (`edmpose`) free of the command line's and training's dependencies.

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
        &["edmpose-robot", "edmpose-geometry", "edmpose-render"],
    ),
    ("edmpose-python", &["edmpose"]),
    (
        "edmpose",
        &[
            "edmpose-robot",
            "edmpose-dataset",
            "edmpose-geometry",
            "edmpose-render",
            "edmpose-regress",
            "edmpose-refine",
        ],
    ),
];

#[test]
fn internal_dependencies_point_down() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut seen = 0;
    let crates = std::fs::read_dir(root.join("crates"))
        .unwrap()
        .map(|e| e.unwrap().path());
    for dir in crates.chain([root.join("python")]) {
        let manifest = std::fs::read_to_string(dir.join("Cargo.toml")).unwrap();
        let name = manifest
            .lines()
            .find_map(|l| l.strip_prefix("name = \""))
            .and_then(|l| l.strip_suffix('"'))
            .unwrap()
            .to_string();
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

/// `cargo tree -e normal -p edmpose`: what a controller that adds `edmpose` compiles. None of
/// the CLI's, plotting's or training's crates may be in it.
#[test]
fn the_library_compiles_no_tooling() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = std::process::Command::new(env!("CARGO"))
        .args([
            "tree",
            "--offline",
            "-e",
            "normal",
            "-p",
            "edmpose",
            "--prefix",
            "none",
            "--format",
            "{p}",
        ])
        .current_dir(root)
        .output()
        .expect("running cargo tree");
    assert!(
        out.status.success(),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let tree = String::from_utf8_lossy(&out.stdout);
    let names: Vec<&str> = tree
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    assert!(
        names.contains(&"edmpose-refine"),
        "unexpected tree:\n{tree}"
    );
    for banned in [
        "clap",
        "anyhow",
        "plotters",
        "candle-core",
        "candle-nn",
        "indicatif",
        "edmpose-cli",
    ] {
        assert!(
            !names.contains(&banned),
            "the library depends on {banned}:\n{tree}"
        );
    }
}

/// The command line is its own crate (the root package), on the library.
#[test]
fn the_cli_is_beside_the_library() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let manifest = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
    assert!(manifest.contains("name = \"edmpose-cli\""));
    assert!(manifest.contains("edmpose.workspace = true"));
    let doc = std::fs::read_to_string(root.join("ARCHITECTURE.md")).unwrap();
    assert!(
        doc.contains("`edmpose-cli`"),
        "ARCHITECTURE.md does not list edmpose-cli"
    );
}
