//! The repository's shape, checked on every `cargo test` (after rust-analyzer's `tidy.rs`): the
//! pure crates' dependency trees free of servers (read from `cargo metadata`, not by grep), no
//! tracked binary files, no file or network IO in the simulator, iceoryx2 and tonic/prost only in
//! their modules, a `//!` line atop every Rust file, and every dependency declared once in the
//! workspace. Each rule lists every offender, so one run says everything that is wrong.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// Tracked files (what git would commit), or every file outside `target`/`.git` without git.
fn files() -> Vec<String> {
    let out = Command::new("git")
        .args(["ls-files", "-z"])
        .current_dir(root())
        .output();
    match out {
        Ok(o) if o.status.success() => String::from_utf8(o.stdout)
            .unwrap()
            .split('\0')
            .filter(|f| !f.is_empty() && root().join(f).is_file())
            .map(String::from)
            .collect(),
        _ => walk(&root(), ""),
    }
}

fn walk(dir: &Path, rel: &str) -> Vec<String> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        let r = if rel.is_empty() {
            name.clone()
        } else {
            format!("{rel}/{name}")
        };
        if matches!(name.as_str(), "target" | ".git" | "runs") {
            continue;
        }
        if e.path().is_dir() {
            out.extend(walk(&e.path(), &r));
        } else {
            out.push(r);
        }
    }
    out
}

fn rust_files() -> Vec<String> {
    files().into_iter().filter(|f| f.ends_with(".rs")).collect()
}

/// Lines of code (comments stripped) of a Rust file.
fn code_lines(f: &str) -> Vec<(usize, String)> {
    let text = std::fs::read_to_string(root().join(f)).unwrap();
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.split("//").next().unwrap_or("").to_string()))
        .collect()
}

fn check(rule: &str, offenders: Vec<String>) {
    assert!(offenders.is_empty(), "tidy: {rule}:\n  {}", offenders.join("\n  "));
}

/// Lines that use any of `needles` in code (not comments), in files under `within` (a path
/// prefix, "" for all) but not under any `allowed` prefix.
fn users(needles: &[&str], within: &str, allowed: &[&str]) -> Vec<String> {
    let mut out = Vec::new();
    for f in rust_files() {
        // This file names what it looks for.
        let me = f == "tests/tests/tidy.rs";
        if me || !f.starts_with(within) || allowed.iter().any(|a| f.starts_with(a)) {
            continue;
        }
        for (n, l) in code_lines(&f) {
            if needles.iter().any(|w| l.contains(w)) {
                out.push(format!("{f}:{n}: {}", l.trim()));
            }
        }
    }
    out
}

#[test]
fn no_binary_files_are_tracked() {
    let mut bad = Vec::new();
    for f in files() {
        let bytes = std::fs::read(root().join(&f)).unwrap();
        let head = &bytes[..bytes.len().min(8192)];
        if head.contains(&0) || (bytes.len() > 1 << 20 && f != "Cargo.lock") {
            bad.push(format!("{f} ({} bytes)", bytes.len()));
        }
    }
    check(
        "binary or over-1-MiB files are tracked (build outputs and downloads stay out)",
        bad,
    );
}

#[test]
fn the_simulator_does_no_file_or_network_io() {
    let bad = users(
        &["std::fs", "std::net", "File::", "TcpStream", "UdpSocket"],
        "sim/",
        &[],
    );
    check(
        "sim/ uses file or network IO (it belongs in `files` or the binaries)",
        bad,
    );
}

#[test]
fn iceoryx2_stays_in_the_transport_modules() {
    let bad = users(
        &["iceoryx2::", "use iceoryx2"],
        "",
        &["replay/src/ingest.rs", "replay/src/ipc.rs"],
    );
    check("iceoryx2 used outside replay::{ingest, ipc}", bad);
}

#[test]
fn tonic_and_prost_stay_in_the_grpc_modules() {
    let grpc_modules = [
        "proto/",
        "replay/src/service/mod.rs",
        "replay/src/service/grpc.rs",
        "replay/src/client.rs",
        "replay/src/wire.rs",
        "learner/src/serve/rpc.rs",
        "learner/src/subscriber.rs",
        // TensorBoard's event files are protobuf.
        "tfevents/",
        // Tests talk to the services as independent clients would.
        "replay/tests/",
        "tests/tests/",
    ];
    let bad = users(&["tonic::", "prost::", "use tonic", "use prost"], "", &grpc_modules);
    check("tonic/prost used outside the gRPC modules", bad);
}

#[test]
fn every_rust_file_starts_with_a_module_doc_line() {
    let bad = rust_files()
        .into_iter()
        .filter(|f| {
            let text = std::fs::read_to_string(root().join(f)).unwrap();
            !text.lines().next().is_some_and(|l| l.starts_with("//!"))
        })
        .collect();
    check("Rust files without a `//!` first line", bad);
}

#[test]
fn every_dependency_is_declared_once_in_the_workspace() {
    let mut bad = Vec::new();
    for f in files().into_iter().filter(|f| f.ends_with("/Cargo.toml")) {
        let mut in_deps = false;
        for (n, l) in std::fs::read_to_string(root().join(&f)).unwrap().lines().enumerate() {
            let l = l.trim();
            if l.starts_with('[') {
                in_deps = l.ends_with("dependencies]");
                continue;
            }
            if in_deps && !l.is_empty() && !l.starts_with('#') && !l.contains("workspace = true") {
                bad.push(format!("{f}:{}: {l}", n + 1));
            }
        }
    }
    check(
        "member dependencies not taken from [workspace.dependencies] (write `name.workspace = true`)",
        bad,
    );
}

/// `cargo metadata` for this workspace on the host platform.
fn metadata() -> serde_json::Value {
    let rustc = Command::new("rustc").arg("-vV").output().expect("run rustc -vV");
    let host = String::from_utf8(rustc.stdout).unwrap();
    let host = host
        .lines()
        .find_map(|l| l.strip_prefix("host: "))
        .expect("rustc names its host");
    serde_json::from_slice(&cargo(&[
        "metadata",
        "--format-version",
        "1",
        "--filter-platform",
        host,
    ]))
    .unwrap()
}

/// The stdout of `cargo ARGS` in the workspace, which must succeed.
fn cargo(args: &[&str]) -> Vec<u8> {
    let out = Command::new(env!("CARGO"))
        .args(args)
        .current_dir(root())
        .output()
        .unwrap_or_else(|e| panic!("run cargo {}: {e}", args[0]));
    assert!(
        out.status.success(),
        "cargo {}: {}",
        args[0],
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

/// The workspace's resolved dependency graph: package name → the names it depends on for building
/// (normal and build dependencies; dev-dependencies never reach a user's build).
fn dependency_graph() -> BTreeMap<String, BTreeSet<String>> {
    let m = metadata();
    let name_of: BTreeMap<&str, &str> = m["packages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["id"].as_str().unwrap(), p["name"].as_str().unwrap()))
        .collect();
    let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for node in m["resolve"]["nodes"].as_array().unwrap() {
        let from = name_of[node["id"].as_str().unwrap()].to_string();
        let deps = g.entry(from).or_default();
        for d in node["deps"].as_array().unwrap() {
            let kinds = d["dep_kinds"].as_array().unwrap();
            if kinds.iter().any(|k| k["kind"].as_str() != Some("dev")) {
                deps.insert(name_of[d["pkg"].as_str().unwrap()].to_string());
            }
        }
    }
    g
}

/// Every package `root` builds on, each with the chain that pulls it in (`a -> b -> c`).
fn closure(g: &BTreeMap<String, BTreeSet<String>>, root: &str) -> BTreeMap<String, String> {
    let mut seen = BTreeMap::from([(root.to_string(), root.to_string())]);
    let mut queue = VecDeque::from([root.to_string()]);
    while let Some(p) = queue.pop_front() {
        for d in g.get(&p).into_iter().flatten() {
            if !seen.contains_key(d) {
                let chain = format!("{} -> {d}", seen[&p]);
                seen.insert(d.clone(), chain);
                queue.push_back(d.clone());
            }
        }
    }
    seen
}

/// The crates that hold no server: the algorithm, the replay core, the simulator and the formats.
const PURE: [&str; 5] = ["algo", "replay-core", "sim", "files", "tfevents"];

#[test]
fn the_pure_crates_build_on_no_server_runtime() {
    let g = dependency_graph();
    let servers = [
        "tokio",
        "tonic",
        "iceoryx2",
        "clap",
        "indicatif",
        "axum",
        "hyper",
        "rustls",
    ];
    let mut bad = Vec::new();
    for c in PURE {
        assert!(g.contains_key(c), "no package {c} in the workspace");
        for (dep, chain) in closure(&g, c) {
            if servers.contains(&dep.as_str()) {
                bad.push(chain);
            }
        }
    }
    check("a pure crate builds on a server runtime or a CLI parser", bad);
}

#[test]
fn eval_and_python_build_on_pure_crates_only() {
    let g = dependency_graph();
    let workspace: BTreeSet<&str> = ["actor", "learner", "replay", "proto", "telemetry", "cli", "eval"]
        .into_iter()
        .chain(PURE)
        .collect();
    // eval's binary parses flags (clap) and shows progress; it needs no network stack.
    let allowed: BTreeSet<&str> = PURE.into_iter().chain(["cli", "eval"]).collect();
    let mut bad = Vec::new();
    for c in ["eval", "ubrl-python"] {
        assert!(g.contains_key(c), "no package {c} in the workspace");
        for (dep, chain) in closure(&g, c) {
            let process_crate = workspace.contains(dep.as_str()) && !allowed.contains(dep.as_str());
            if process_crate || ["tokio", "tonic", "iceoryx2", "axum", "hyper"].contains(&dep.as_str()) {
                bad.push(chain);
            }
        }
    }
    check(
        "eval or the Python module builds on a process crate or a network stack",
        bad,
    );
}

/// The files of a target's module tree: its root and every `mod name;` it declares, recursively.
fn module_tree(root_file: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut queue = VecDeque::from([root_file.to_path_buf()]);
    while let Some(f) = queue.pop_front() {
        let Ok(text) = std::fs::read_to_string(&f) else {
            continue;
        };
        let stem = f.file_stem().unwrap().to_string_lossy().to_string();
        // `main.rs`, `lib.rs` and `mod.rs` declare modules beside them; `a.rs` declares them in `a/`.
        let dir = match stem.as_str() {
            "main" | "lib" | "mod" => f.parent().unwrap().to_path_buf(),
            _ => f.with_extension(""),
        };
        for l in text.lines() {
            let l = l.trim_start_matches("pub ").trim_start_matches("pub(crate) ");
            if let Some(name) = l.strip_prefix("mod ").and_then(|r| r.strip_suffix(';')) {
                for cand in [dir.join(format!("{name}.rs")), dir.join(name).join("mod.rs")] {
                    if cand.is_file() {
                        queue.push_back(cand);
                    }
                }
            }
        }
        out.push(f);
    }
    out
}

#[test]
fn no_tests_hide_in_targets_built_without_their_harness() {
    // `test = false` saves `cargo test` a compile and a link of a binary, but a test written in
    // such a target would never run: refuse one.
    let m = metadata();
    let mut bad = Vec::new();
    for t in m["packages"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p["source"].is_null())
    {
        for target in t["targets"].as_array().unwrap() {
            if target["test"].as_bool() != Some(false) {
                continue;
            }
            for f in module_tree(Path::new(target["src_path"].as_str().unwrap())) {
                let text = std::fs::read_to_string(&f).unwrap();
                if text.contains("#[test]") || text.contains("#[cfg(test)]") {
                    bad.push(format!("{} (target {})", f.display(), target["name"]));
                }
            }
        }
    }
    check(
        "a target built with `test = false` holds tests that `cargo test` would never run",
        bad,
    );
}

/// Each package's features (`name vX.Y.Z` → features) as `cargo tree ARGS` resolves them.
fn resolved_features(args: &[&str]) -> BTreeMap<String, BTreeSet<String>> {
    let tree = [&["tree"], args, &["--prefix", "none", "--format", "{p}|{f}"]].concat();
    let mut m: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for l in String::from_utf8(cargo(&tree)).unwrap().lines() {
        let Some((pkg, features)) = l.split_once('|') else {
            continue;
        };
        // `name v1.2.3 (/path)` for a workspace member: the name and version are the key.
        let key = pkg.split(" (").next().unwrap().to_string();
        let f = features.trim_end_matches(" (*)");
        m.entry(key)
            .or_default()
            .extend(f.split(',').filter(|s| !s.is_empty()).map(String::from));
    }
    m
}

#[test]
fn the_wheel_resolves_its_dependencies_as_the_tests_do() {
    // maturin builds the Python package alone; where a dependency resolves with other features
    // than in `cargo test --workspace`, the wheel recompiles it and everything above it.
    let tests = resolved_features(&["--workspace", "--edges", "normal,dev"]);
    let wheel = resolved_features(&["--package", "ubrl-python", "--edges", "normal"]);
    assert!(wheel.len() > 50, "cargo tree listed {} packages", wheel.len());
    let bad = wheel
        .iter()
        .filter(|(p, f)| tests.get(*p) != Some(f))
        .map(|(p, f)| format!("{p}: the wheel {f:?}, the tests {:?}", tests.get(p)))
        .collect();
    check(
        "the wheel's dependencies resolve with other features than the tests' (name them in python/Cargo.toml)",
        bad,
    );
}

#[test]
fn the_crates_built_unoptimised_run_only_at_build_time() {
    // `[profile.dev.package]` puts build-time crates at opt-level 0; one that a test or binary
    // also runs would make the tests slower without anyone noticing.
    let manifest = std::fs::read_to_string(root().join("Cargo.toml")).unwrap();
    let section = manifest
        .split("[profile.dev.package]")
        .nth(1)
        .expect("Cargo.toml has a [profile.dev.package] table");
    let section = section.split("\n[").next().unwrap();
    let unoptimised: Vec<&str> = section
        .lines()
        .filter(|l| l.replace(' ', "").ends_with("={opt-level=0}"))
        .map(|l| l.split('=').next().unwrap().trim())
        .collect();
    assert!(
        unoptimised.len() > 10,
        "read {unoptimised:?} from [profile.dev.package]"
    );
    let runtime = resolved_features(&["--workspace", "--edges", "normal,dev,no-proc-macro"]);
    let names: BTreeSet<&str> = runtime.keys().map(|k| k.split(' ').next().unwrap()).collect();
    let bad = unoptimised
        .iter()
        .filter(|c| names.contains(*c))
        .map(|c| format!("{c} is built at opt-level 0 but also runs in the tests or the binaries"))
        .collect();
    check(
        "a crate in [profile.dev.package] at opt-level 0 is not a build-time crate",
        bad,
    );
}
