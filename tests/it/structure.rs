//! The crate structure ARCHITECTURE.md promises: no service crate (`services/*`) depends on
//! another service crate. What stages share lives in `shared/` (bus, config, messages),
//! `model/` (ONNX Runtime, the mapping model) and `face/` (motion transfer), never in another
//! stage.

use std::path::{Path, PathBuf};

fn metadata() -> serde_json::Value {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = std::process::Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("cargo metadata prints JSON")
}

fn is_service(dir: &Path) -> bool {
    let services = Path::new(env!("CARGO_MANIFEST_DIR")).join("services");
    dir.starts_with(&services)
}

/// (name, directory) of a path dependency.
type PathDep = (String, PathBuf);

/// (package name, its directory, its path dependencies).
fn packages(meta: &serde_json::Value) -> Vec<(String, PathBuf, Vec<PathDep>)> {
    meta["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .map(|p| {
            let dir = PathBuf::from(p["manifest_path"].as_str().expect("manifest path"))
                .parent()
                .expect("a directory")
                .to_path_buf();
            let deps = p["dependencies"]
                .as_array()
                .expect("dependencies")
                .iter()
                .filter_map(|d| {
                    let path = d["path"].as_str()?;
                    Some((d["name"].as_str()?.to_string(), PathBuf::from(path)))
                })
                .collect();
            (p["name"].as_str().expect("name").to_string(), dir, deps)
        })
        .collect()
}

#[test]
fn no_service_crate_depends_on_another_service_crate() {
    let meta = metadata();
    let pkgs = packages(&meta);
    let services: Vec<_> = pkgs.iter().filter(|p| is_service(&p.1)).collect();
    assert_eq!(
        services.len(),
        4,
        "the four stage crates: {:?}",
        services.iter().map(|p| &p.0).collect::<Vec<_>>()
    );
    let mut bad = Vec::new();
    for (name, _, deps) in &services {
        for (dep, dir) in deps {
            if is_service(dir) {
                bad.push(format!("{name} -> {dep}"));
            }
        }
    }
    assert!(bad.is_empty(), "service crates import each other: {bad:?}");
}

#[test]
fn the_command_depends_on_no_service_crate() {
    let meta = metadata();
    let root = packages(&meta)
        .into_iter()
        .find(|p| p.0 == "x2c")
        .expect("the x2c package");
    let bad: Vec<_> = root.2.iter().filter(|d| is_service(&d.1)).collect();
    assert!(bad.is_empty(), "x2c depends on service crates: {bad:?}");
}

/// The `x2c` command sends cross-host requests through its host's bridge over the bus, so it
/// links no Zenoh (nor tokio, rustls): only `x2c-bridge` does. Walks the resolved graph of
/// normal and build dependencies.
#[test]
fn the_command_has_no_path_to_zenoh() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = std::process::Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--offline",
            "--filter-platform",
        ])
        .arg(format!("{}-unknown-linux-gnu", std::env::consts::ARCH))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    let nodes = meta["resolve"]["nodes"].as_array().expect("resolve graph");
    let name_of = |id: &str| {
        meta["packages"]
            .as_array()
            .and_then(|ps| ps.iter().find(|p| p["id"] == id))
            .and_then(|p| p["name"].as_str())
            .unwrap_or_default()
            .to_string()
    };
    let root = meta["packages"]
        .as_array()
        .and_then(|ps| ps.iter().find(|p| p["name"] == "x2c"))
        .and_then(|p| p["id"].as_str())
        .expect("the x2c package")
        .to_string();
    // Breadth first, remembering how each package was reached.
    let mut via: std::collections::HashMap<String, String> = Default::default();
    let mut queue = std::collections::VecDeque::from([root.clone()]);
    while let Some(id) = queue.pop_front() {
        let node = nodes.iter().find(|n| n["id"] == id.as_str()).expect("node");
        for dep in node["deps"].as_array().into_iter().flatten() {
            let runtime = dep["dep_kinds"]
                .as_array()
                .into_iter()
                .flatten()
                .any(|k| k["kind"].is_null() || k["kind"] == "build");
            let pkg = dep["pkg"].as_str().unwrap_or_default().to_string();
            if runtime && pkg != root && !via.contains_key(&pkg) {
                via.insert(pkg.clone(), id.clone());
                queue.push_back(pkg);
            }
        }
    }
    if let Some(z) = via.keys().find(|id| name_of(id) == "zenoh") {
        let mut path = vec![name_of(z)];
        let mut at = z.clone();
        while let Some(parent) = via.get(&at) {
            path.push(name_of(parent));
            at = parent.clone();
        }
        path.reverse();
        panic!("x2c reaches zenoh: {}", path.join(" -> "));
    }
}
