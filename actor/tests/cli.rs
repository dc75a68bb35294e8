//! The `actor` binary end to end where no other process is needed: bad options and an absent
//! learner give clear errors in bounded time.

use std::process::Command;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_actor");

#[test]
fn without_a_learner_the_actor_fails_clearly_and_in_time() {
    let t0 = Instant::now();
    let out = Command::new(BIN)
        .args(["--id", "3", "--learner", "127.0.0.1:9", "--connect-timeout", "1"])
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    assert!(t0.elapsed() < Duration::from_secs(20));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no weights from the learner at 127.0.0.1:9"), "{err}");
}

#[test]
fn bad_options_are_refused() {
    let out = Command::new(BIN)
        .args(["--id", "1", "--batch", "0"])
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("batch must be in 1..=4096"));
}
