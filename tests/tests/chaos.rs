//! The chaos run, short: ten seeded random faults (SIGKILL, SIGTERM, SIGSTOP to any of the four
//! processes, each restarted) during one run, then the audit of `ubrl_tests::chaos`. A longer or
//! other-seeded run: `deploy/chaos.sh SEED [SECONDS]`; `CHAOS_SEED` picks this test's seed.

use ubrl_tests::chaos::{self, ChaosOptions};

#[test]
fn ten_random_faults_lose_nothing_and_leave_nothing() {
    // Cargo runs test binaries one at a time, so the distributed tests never share the machine's
    // iceoryx2 namespace with this one; the audit checks it leaves nothing behind.
    let seed = std::env::var("CHAOS_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    let o = ChaosOptions {
        seed,
        frames: 16_000,
        faults: 10,
        stage_every: 1_000,
        verbose: true,
    };
    let r = chaos::run(&o).unwrap_or_else(|e| panic!("seed {seed}: {e}"));
    println!("{}", chaos::table(&r));
    assert_eq!(r.faults, 10);
    assert_eq!(r.faults_by_kind.values().sum::<u64>(), 10);
    r.check(o.frames).unwrap_or_else(|e| panic!("seed {seed}: {e}"));
}
