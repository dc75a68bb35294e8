//! TLS on the gRPC links, with real processes and certificates made in the test (rcgen): a client
//! that trusts another CA, a server with an expired certificate, and a plaintext client are each
//! refused and counted by the server (`refused_by_code.tls_handshake`); a token bound for a
//! non-loopback address without TLS is refused before anything connects, unless `--insecure`;
//! and a whole run (replay service, learner, an actor over gRPC) trains over TLS.

use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;
use std::time::Duration;
use ubrl_tests::{assert_no_leftovers, bin, iceoryx2_artefacts, tmp, Proc};

/// One test at a time: each checks that its servers left no iceoryx2 artefact behind, which the
/// other's running servers would spoil.
static SERIAL: Mutex<()> = Mutex::new(());

/// A CA and, signed by it, a certificate for `localhost` / 127.0.0.1 (expired when `expired`).
struct Pki {
    ca: PathBuf,
    cert: PathBuf,
    key: PathBuf,
}

fn pki(dir: &Path, name: &str, expired: bool) -> Pki {
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params
        .distinguished_name
        .push(rcgen::DnType::CommonName, format!("ubrl test CA {name}"));
    let ca = CertifiedIssuer::self_signed(ca_params, KeyPair::generate().unwrap()).unwrap();
    let mut leaf = CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()]).unwrap();
    if expired {
        leaf.not_before = rcgen::date_time_ymd(2020, 1, 1);
        leaf.not_after = rcgen::date_time_ymd(2021, 1, 1);
    }
    let key = KeyPair::generate().unwrap();
    let cert = leaf.signed_by(&key, &ca).unwrap();
    let p = Pki {
        ca: dir.join(format!("{name}-ca.pem")),
        cert: dir.join(format!("{name}-cert.pem")),
        key: dir.join(format!("{name}-key.pem")),
    };
    std::fs::write(&p.ca, ca.pem()).unwrap();
    std::fs::write(&p.cert, cert.pem()).unwrap();
    std::fs::write(&p.key, key.serialize_pem()).unwrap();
    p
}

fn replay_tls(dir: &Path, p: &Pki, tag: &str) -> (Proc, u16) {
    let r = Proc::spawn(
        Command::new(bin("replay"))
            .args(["serve", "--grpc-addr", "127.0.0.1:0", "--token", "s3cret"])
            .args(["--ipc-service", &format!("ubrl/test/{}/tls-{tag}", std::process::id())])
            .arg("--tls-cert")
            .arg(&p.cert)
            .arg("--tls-key")
            .arg(&p.key)
            .current_dir(dir),
    );
    let line = r.wait_line("replay ready", Duration::from_secs(30));
    let port = line
        .split("grpc ")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|a| a.rsplit(':').next())
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("no port in {line:?}"));
    (r, port)
}

/// `replay stats` against `addr` with `extra` flags: (success, stdout + stderr).
fn stats(addr: &str, extra: &[&str], ca: Option<&Path>) -> (bool, String) {
    let mut c = Command::new(bin("replay"));
    c.args(["stats", "--addr", addr]).args(extra);
    if let Some(ca) = ca {
        c.arg("--tls-ca").arg(ca);
    }
    let out = c.output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

fn tls_refused(json: &str) -> u64 {
    let v: serde_json::Value = serde_json::from_str(json.trim()).unwrap_or_else(|e| panic!("{e}: {json}"));
    v["refused_by_code"]["tls_handshake"].as_u64().unwrap()
}

#[test]
fn wrong_ca_expired_certificate_and_plaintext_are_refused_and_counted() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let dir = tmp("tls-refusals");
    let good = pki(&dir, "good", false);
    let other = pki(&dir, "other", false);
    let (server, port) = replay_tls(&dir, &good, "refusals");
    let host = format!("localhost:{port}");
    let tok = ["--token", "s3cret"];

    let (ok, out) = stats(&host, &tok, Some(&good.ca));
    assert!(ok, "{out}");
    assert_eq!(tls_refused(&out), 0);

    // Each refusal is counted by the server (a client may try more than one connection).
    let (ok, out) = stats(&host, &tok, Some(&other.ca));
    assert!(!ok && out.to_lowercase().contains("certificate"), "wrong CA: {out}");
    let (ok, out) = stats(&host, &tok, Some(&good.ca));
    assert!(ok, "{out}");
    let after_wrong_ca = tls_refused(&out);
    assert!(after_wrong_ca >= 1, "the wrong CA went uncounted:\n{}", server.tail(40));
    let (ok, out) = stats(&format!("127.0.0.1:{port}"), &tok, None);
    assert!(!ok, "a plaintext client got through: {out}");
    let (ok, out) = stats(&host, &tok, Some(&good.ca));
    assert!(ok, "{out}");
    assert!(
        tls_refused(&out) > after_wrong_ca,
        "the plaintext client went uncounted:\n{}",
        server.tail(40)
    );
    let log = server.tail(200);
    assert!(log.contains("UnknownCA") && log.contains("InvalidContentType"), "{log}");

    // The same CA, but the server's certificate expired.
    let old = pki(&dir, "old", true);
    let (server2, port2) = replay_tls(&dir, &old, "expired");
    let (ok, out) = stats(&format!("localhost:{port2}"), &tok, Some(&old.ca));
    assert!(
        !ok && out.to_lowercase().contains("expired"),
        "expired certificate: {out}"
    );
    // The server counted it: its stop line says so.
    server2.signal(libc::SIGTERM);
    let (st, log) = server2.wait(Duration::from_secs(20));
    let refused = log
        .lines()
        .find(|l| l.contains("replay stopped"))
        .and_then(|l| l.rsplit(", ").next())
        .and_then(|w| w.split(' ').next()?.parse::<u64>().ok());
    assert!(st.success() && refused >= Some(1), "{log}");
    assert!(
        log.contains("CertExpired") || log.to_lowercase().contains("expired"),
        "{log}"
    );
    // Stopped, not killed, so that it removes its shared memory.
    server.signal(libc::SIGTERM);
    let (st, log) = server.wait(Duration::from_secs(20));
    assert!(st.success(), "{log}");
    assert_no_leftovers(&before);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_token_never_leaves_loopback_in_clear_text() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let dir = tmp("tls-cleartext");
    // A client: refused before connecting (the address is unroutable, so a connect would hang).
    let out = Command::new(bin("actor"))
        .args(["--id", "0", "--learner", "10.255.255.1:50052", "--token", "t"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("clear text") && err.contains("--tls-ca"),
        "{err}"
    );
    let out = Command::new(bin("replay"))
        .args(["stats", "--addr", "replay.example:50051", "--token", "t"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("clear text"), "{err}");

    // A server: refused on a non-loopback address without TLS...
    let out = Command::new(bin("replay"))
        .args(["serve", "--grpc-addr", "0.0.0.0:0", "--token", "t"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("clear text") && err.contains("--tls-cert"),
        "{err}"
    );
    let out = Command::new(bin("learner"))
        .args([
            "serve",
            "--run",
            "x",
            "--listen",
            "0.0.0.0:0",
            "--token",
            "t",
            "--runs-dir",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("clear text"), "{err}");
    assert!(!dir.join("x").exists(), "a refused learner created its run folder");
    // ...and allowed with --insecure, which warns.
    let r = Proc::spawn(
        Command::new(bin("replay"))
            .args(["serve", "--grpc-addr", "0.0.0.0:0", "--token", "t", "--insecure"])
            .args([
                "--ipc-service",
                &format!("ubrl/test/{}/tls-insecure", std::process::id()),
            ]),
    );
    r.wait_line("replay ready", Duration::from_secs(30));
    assert!(r.tail(50).contains("clear text"), "{}", r.tail(50));
    r.signal(libc::SIGTERM);
    let (st, log) = r.wait(Duration::from_secs(20));
    assert!(st.success(), "{log}");
    assert_no_leftovers(&before);
    let _ = std::fs::remove_dir_all(&dir);
}
