//! Every way of starting the binaries outside Rust (the Kubernetes base rendered by
//! `kubectl kustomize`, `deploy/compose.yaml`, the Slurm script and `deploy/run-local.sh`) is
//! checked against the binaries' own `--help`: every flag and every `UBRL_*` variable they set must
//! exist, every listening port must be declared, every address a client dials must be a server
//! that listens there (a Service in Kubernetes, a service on a shared network in Compose). A
//! renamed flag breaks this test, not a cluster.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use ubrl_tests::bin;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// The binaries that take a subcommand first.
const WITH_SUBCOMMANDS: [&str; 3] = ["replay", "learner", "eval"];

/// One way a binary is started: which, its arguments, the environment variables it is given,
/// and the probe command run in the same container (which sees the same environment).
#[derive(Debug, Clone)]
struct Launch {
    origin: String,
    binary: String,
    args: Vec<String>,
    env: Vec<String>,
    probe: Option<Box<Launch>>,
}

impl Launch {
    fn subcommand(&self) -> Option<&str> {
        WITH_SUBCOMMANDS
            .contains(&self.binary.as_str())
            .then(|| self.args.iter().find(|a| !a.starts_with('-')).map(String::as_str))
            .flatten()
    }

    /// The value after `flag` (`--flag V` or `--flag=V`).
    fn value(&self, flag: &str) -> Option<&str> {
        let i = self
            .args
            .iter()
            .position(|a| a == flag || a.starts_with(&format!("{flag}=")))?;
        match self.args[i].split_once('=') {
            Some((_, v)) => Some(v),
            None => self.args.get(i + 1).map(String::as_str),
        }
    }
}

/// `BINARY [SUB] --help` as a set of words (flags and `[env: NAME]` names among them).
fn help_words(binary: &str, sub: Option<&str>, cache: &mut BTreeMap<String, BTreeSet<String>>) -> BTreeSet<String> {
    let key = format!("{binary} {}", sub.unwrap_or(""));
    cache
        .entry(key)
        .or_insert_with(|| {
            let mut c = Command::new(bin(binary));
            c.args(sub).arg("--help");
            let out = c.output().unwrap();
            assert!(out.status.success(), "{c:?}: {}", String::from_utf8_lossy(&out.stderr));
            String::from_utf8_lossy(&out.stdout)
                .split(|ch: char| ch.is_whitespace() || "[],=<>".contains(ch))
                .filter(|w| !w.is_empty())
                .map(str::to_string)
                .collect()
        })
        .clone()
}

/// Every flag and UBRL_* variable of every launch exists in the binary's help; returns the
/// problems found.
fn check_flags(launches: &[Launch]) -> Vec<String> {
    let mut cache = BTreeMap::new();
    let mut bad = Vec::new();
    for l in launches {
        assert!(
            ["replay", "learner", "actor", "eval"].contains(&l.binary.as_str()),
            "{}: unknown binary {}",
            l.origin,
            l.binary
        );
        let words = help_words(&l.binary, l.subcommand(), &mut cache);
        for a in &l.args {
            let flag = a.split('=').next().unwrap();
            if flag.starts_with("--") && !words.contains(flag) {
                bad.push(format!(
                    "{}: `{} {}` has no flag {flag}",
                    l.origin,
                    l.binary,
                    l.subcommand().unwrap_or("")
                ));
            }
        }
        if let Some(p) = &l.probe {
            bad.extend(check_flags(std::slice::from_ref(p.as_ref())));
        }
        // A variable must be read by the container's binary or by its probe.
        let probe_words = l
            .probe
            .as_ref()
            .map(|p| help_words(&p.binary, p.subcommand(), &mut cache))
            .unwrap_or_default();
        for v in l.env.iter().filter(|v| v.starts_with("UBRL_")) {
            if !words.contains(v.as_str()) && !probe_words.contains(v.as_str()) {
                bad.push(format!("{}: `{}` reads no variable {v}", l.origin, l.binary));
            }
        }
    }
    bad
}

fn yaml_docs(text: &str) -> Vec<serde_yaml::Value> {
    use serde::Deserialize;
    serde_yaml::Deserializer::from_str(text)
        .map(|d| serde_yaml::Value::deserialize(d).unwrap())
        .filter(|v| !v.is_null())
        .collect()
}

fn strings(v: &serde_yaml::Value) -> Vec<String> {
    v.as_sequence()
        .map(|s| {
            s.iter()
                .map(|x| x.as_str().map(str::to_string).unwrap_or_else(|| format!("{x:?}")))
                .collect()
        })
        .unwrap_or_default()
}

fn binary_of(path: &str) -> String {
    path.rsplit('/').next().unwrap().to_string()
}

/// The port of a listen address like `0.0.0.0:50051`.
fn port_of(addr: &str) -> Option<u16> {
    addr.rsplit(':').next()?.parse().ok()
}

// ---------------------------------------------------------------------------------------------
// Kubernetes

struct PodContainer {
    launch: Launch,
    ports: BTreeMap<String, u16>,
    pod_labels: BTreeMap<String, String>,
}

fn k8s_containers(docs: &[serde_yaml::Value]) -> Vec<PodContainer> {
    let mut out = Vec::new();
    for d in docs.iter().filter(|d| d["kind"] == "Job") {
        let name = d["metadata"]["name"].as_str().unwrap();
        let pod = &d["spec"]["template"];
        let labels: BTreeMap<String, String> = pod["metadata"]["labels"]
            .as_mapping()
            .map(|m| {
                m.iter()
                    .map(|(k, v)| (k.as_str().unwrap().into(), v.as_str().unwrap().into()))
                    .collect()
            })
            .unwrap_or_default();
        for kind in ["initContainers", "containers"] {
            for c in pod["spec"][kind].as_sequence().into_iter().flatten() {
                let cname = c["name"].as_str().unwrap();
                let cmd = strings(&c["command"]);
                assert_eq!(
                    cmd.len(),
                    1,
                    "job {name} container {cname}: command is the binary alone"
                );
                let env: Vec<String> = c["env"]
                    .as_sequence()
                    .into_iter()
                    .flatten()
                    .map(|e| e["name"].as_str().unwrap().to_string())
                    .collect();
                let ports = c["ports"]
                    .as_sequence()
                    .into_iter()
                    .flatten()
                    .map(|p| {
                        (
                            p["name"].as_str().unwrap().to_string(),
                            p["containerPort"].as_u64().unwrap() as u16,
                        )
                    })
                    .collect();
                let probe = strings(&c["startupProbe"]["exec"]["command"]);
                let probe = (!probe.is_empty()).then(|| {
                    Box::new(Launch {
                        origin: format!("k8s job {name} container {cname} startup probe"),
                        binary: binary_of(&probe[0]),
                        args: probe[1..].to_vec(),
                        env: vec![],
                        probe: None,
                    })
                });
                out.push(PodContainer {
                    launch: Launch {
                        origin: format!("k8s job {name} container {cname}"),
                        binary: binary_of(&cmd[0]),
                        args: strings(&c["args"]),
                        env,
                        probe,
                    },
                    ports,
                    pod_labels: labels.clone(),
                });
            }
        }
    }
    out
}

/// Ports a container's server flags listen on.
fn listens(l: &Launch) -> Vec<u16> {
    ["--grpc-addr", "--listen"]
        .iter()
        .filter_map(|f| l.value(f).and_then(port_of))
        .collect()
}

/// Addresses a launch dials.
fn dials(l: &Launch) -> Vec<String> {
    let mut v: Vec<String> = ["--learner", "--replay", "--replay-grpc"]
        .iter()
        .filter_map(|f| l.value(f).map(str::to_string))
        .collect();
    if l.subcommand() == Some("stats") {
        v.extend(l.value("--addr").map(str::to_string));
    }
    v
}

fn check_k8s(text: &str) -> Vec<String> {
    let docs = yaml_docs(text);
    let containers = k8s_containers(&docs);
    assert!(
        containers.len() >= 6,
        "the training pod, the remote actors and eval: {}",
        containers.len()
    );
    let launches: Vec<Launch> = containers.iter().map(|c| c.launch.clone()).collect();
    let mut bad = check_flags(&launches);
    // Servers declare the ports they listen on.
    for c in &containers {
        for p in listens(&c.launch) {
            if !c.ports.values().any(|q| *q == p) {
                bad.push(format!(
                    "{}: listens on {p} but declares no containerPort {p}",
                    c.launch.origin
                ));
            }
        }
    }
    // Services: (name, port) -> the container port their targetPort names.
    let mut services = BTreeMap::new();
    for s in docs.iter().filter(|d| d["kind"] == "Service") {
        let name = s["metadata"]["name"].as_str().unwrap().to_string();
        let sel: BTreeMap<String, String> = s["spec"]["selector"]
            .as_mapping()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.as_str().unwrap().into(), v.as_str().unwrap().into()))
            .collect();
        for p in s["spec"]["ports"].as_sequence().unwrap() {
            let port = p["port"].as_u64().unwrap() as u16;
            let target = p["targetPort"].as_str().unwrap().to_string();
            let backing = containers
                .iter()
                .find(|c| sel.iter().all(|(k, v)| c.pod_labels.get(k) == Some(v)) && c.ports.contains_key(&target));
            match backing {
                Some(c) => {
                    services.insert((name.clone(), port), c.ports[&target]);
                }
                None => bad.push(format!(
                    "service {name}: no selected container has a port named {target}"
                )),
            }
        }
    }
    // Clients dial a Service with that port, or a port served in their own pod.
    for c in &containers {
        for addr in dials(&c.launch) {
            let (host, port) = addr.rsplit_once(':').unwrap();
            let port: u16 = port.parse().unwrap();
            let ok = if host == "localhost" || host == "127.0.0.1" {
                containers
                    .iter()
                    .any(|o| o.pod_labels == c.pod_labels && listens(&o.launch).contains(&port))
            } else {
                services.contains_key(&(host.to_string(), port))
            };
            if !ok {
                bad.push(format!("{}: dials {addr}, which nothing serves", c.launch.origin));
            }
        }
    }
    bad
}

#[test]
fn the_kubernetes_manifests_match_the_binaries() {
    let out = match Command::new("kubectl")
        .args(["kustomize"])
        .arg(root().join("deploy/k8s"))
        .output()
    {
        Err(e) => {
            println!("SKIPPED: kubectl is not installed ({e}); .ci/run installs it");
            return;
        }
        Ok(o) => o,
    };
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    let bad = check_k8s(&text);
    assert!(bad.is_empty(), "{}", bad.join("\n"));
    // The check bites: a renamed flag, an undeclared port and a Service nobody backs are caught.
    for (from, to, what) in [
        ("--replay-grpc", "--replay-rpc", "has no flag --replay-rpc"),
        ("--ipc-service", "--ipc-name", "has no flag --ipc-name"),
        ("UBRL_TOKEN_FILE", "UBRL_TOKENFILE", "reads no variable UBRL_TOKENFILE"),
        (
            "containerPort: 50052",
            "containerPort: 50053",
            "declares no containerPort 50052",
        ),
        ("ubrl-learner:50052", "ubrl-lerner:50052", "dials ubrl-lerner:50052"),
    ] {
        assert!(text.contains(from), "{from}");
        let broken = check_k8s(&text.replacen(from, to, 1));
        assert!(broken.iter().any(|b| b.contains(what)), "{from} -> {to}: {broken:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// Docker Compose

/// `${VAR:-default}` with the default.
fn defaults(s: &str) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find("${") {
        out.push_str(&rest[..i]);
        let end = rest[i..].find('}').unwrap() + i;
        let inner = &rest[i + 2..end];
        out.push_str(inner.split_once(":-").map_or("", |(_, d)| d));
        rest = &rest[end + 1..];
    }
    out + rest
}

fn check_compose(text: &str) -> Vec<String> {
    let doc: serde_yaml::Value = serde_yaml::from_str(&defaults(text)).unwrap();
    let mut doc = doc;
    doc.apply_merge().unwrap();
    let services = doc["services"].as_mapping().unwrap();
    let mut launches = Vec::new();
    let mut listening: BTreeMap<(String, u16), BTreeSet<String>> = BTreeMap::new();
    let nets = |s: &serde_yaml::Value| -> BTreeSet<String> { strings(&s["networks"]).into_iter().collect() };
    for (name, s) in services {
        let name = name.as_str().unwrap().to_string();
        let entry = strings(&s["entrypoint"]);
        assert_eq!(entry.len(), 1, "service {name}: the entrypoint is the binary alone");
        let env: Vec<String> = s["environment"]
            .as_mapping()
            .map(|m| m.keys().map(|k| k.as_str().unwrap().to_string()).collect())
            .unwrap_or_default();
        let hc = strings(&s["healthcheck"]["test"]);
        let probe = (hc.first().map(String::as_str) == Some("CMD")).then(|| {
            Box::new(Launch {
                origin: format!("compose service {name} healthcheck"),
                binary: binary_of(&hc[1]),
                args: hc[2..].to_vec(),
                env: vec![],
                probe: None,
            })
        });
        let l = Launch {
            origin: format!("compose service {name}"),
            binary: binary_of(&entry[0]),
            args: strings(&s["command"]),
            env,
            probe,
        };
        for p in listens(&l) {
            listening.insert((name.clone(), p), nets(s));
        }
        launches.push(l);
    }
    let mut bad = check_flags(&launches);
    for l in launches
        .iter()
        .flat_map(|l| std::iter::once(l).chain(l.probe.as_deref()))
    {
        let service = l
            .origin
            .trim_start_matches("compose service ")
            .split(' ')
            .next()
            .unwrap();
        let mine = nets(&doc["services"][service]);
        for addr in dials(l) {
            let (host, port) = addr.rsplit_once(':').unwrap();
            if host == "localhost" {
                continue;
            }
            match listening.get(&(host.to_string(), port.parse().unwrap())) {
                Some(theirs) if !theirs.is_disjoint(&mine) => {}
                Some(_) => bad.push(format!("{}: dials {addr} but shares no network with it", l.origin)),
                None => bad.push(format!("{}: dials {addr}, which nothing serves", l.origin)),
            }
        }
    }
    bad
}

#[test]
fn the_compose_file_matches_the_binaries() {
    let text = std::fs::read_to_string(root().join("deploy/compose.yaml")).unwrap();
    let bad = check_compose(&text);
    assert!(bad.is_empty(), "{}", bad.join("\n"));
    for (from, to, what) in [
        ("\"--replay-grpc\"", "\"--replay-rpc\"", "has no flag --replay-rpc"),
        ("UBRL_TLS_CA:", "UBRL_TLSCA:", "reads no variable UBRL_TLSCA"),
        ("\"learner:50052\"", "\"learner:50053\"", "which nothing serves"),
    ] {
        assert!(text.contains(from), "{from}");
        let broken = check_compose(&text.replacen(from, to, 1));
        assert!(broken.iter().any(|b| b.contains(what)), "{from} -> {to}: {broken:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// Shell scripts

/// `"$BIN/name" args...` invocations of a shell script (continuation lines joined), with the
/// literal flags they pass (words that start with `--`; `"${ARR[@]}"` expansions are not flags).
fn script_launches(path: &Path) -> Vec<Launch> {
    let text = std::fs::read_to_string(path).unwrap().replace("\\\n", " ");
    let mut out = Vec::new();
    for line in text.lines().filter(|l| !l.trim_start().starts_with('#')) {
        let mut rest = line;
        while let Some(i) = rest.find("\"$BIN/") {
            let after = &rest[i + 6..];
            let name: String = after.chars().take_while(|c| c.is_ascii_alphanumeric()).collect();
            let tail = &after[name.len()..];
            let end = tail.find(['>', '|', '&', ';', ')']).unwrap_or(tail.len());
            let args = tail[..end]
                .trim_start_matches('"')
                .split_whitespace()
                .map(|w| w.trim_matches('"').to_string())
                .filter(|w| !w.starts_with('$') && !w.is_empty())
                .collect();
            out.push(Launch {
                origin: format!("{} `{}`", path.file_name().unwrap().to_string_lossy(), line.trim()),
                binary: name,
                args,
                env: vec![],
                probe: None,
            });
            rest = &tail[end..];
        }
    }
    out
}

#[test]
fn the_slurm_and_local_scripts_match_the_binaries() {
    for script in ["deploy/slurm/train.sbatch", "deploy/run-local.sh"] {
        let launches = script_launches(&root().join(script));
        assert!(launches.len() >= 4, "{script}: {launches:?}");
        let bad = check_flags(&launches);
        assert!(bad.is_empty(), "{}", bad.join("\n"));
    }
    let mut l = script_launches(&root().join("deploy/slurm/train.sbatch"));
    let actor = l
        .iter_mut()
        .find(|l| l.args.iter().any(|a| a == "--id-from-env"))
        .unwrap();
    for a in &mut actor.args {
        if a == "--id-offset" {
            *a = "--id-shift".into();
        }
    }
    assert!(check_flags(&l).iter().any(|b| b.contains("--id-shift")));
}

#[test]
fn the_chaos_script_uses_only_flags_the_chaos_binary_has() {
    let script = std::fs::read_to_string(root().join("deploy/chaos.sh")).unwrap();
    let line = script
        .lines()
        .find(|l| l.contains("\"$BIN/chaos\""))
        .expect("deploy/chaos.sh runs $BIN/chaos");
    let out = Command::new(env!("CARGO_BIN_EXE_chaos"))
        .arg("--help")
        .output()
        .unwrap();
    let help = String::from_utf8_lossy(&out.stdout);
    let flags: Vec<&str> = line.split_whitespace().filter(|w| w.starts_with("--")).collect();
    assert!(flags.contains(&"--seed") && flags.contains(&"--frames"), "{line}");
    for f in flags {
        assert!(help.contains(&format!("{f} ")), "chaos has no {f}:\n{help}");
    }
}
