//! What the four binaries (`actor`, `learner`, `replay`, `eval`) share on their command lines, in
//! one place: logging to stderr (`RUST_LOG`, default `info`), the default SIGPIPE disposition for
//! commands that only print, and the actor id an orchestrator hands out. The network flags (token,
//! TLS) live with the links they configure, in `proto::args`, so `eval` needs no network stack.

/// Log to stderr, filtered by `RUST_LOG` (default `info`); stdout stays for results.
pub fn init_tracing() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// For commands that only print (`... | head`): die quietly on a closed stdout, as a Unix filter
/// does, instead of panicking in `println!` (Rust ignores SIGPIPE, so the write fails with EPIPE).
/// Not for servers, which write to sockets and must see EPIPE. Call before starting threads.
pub fn default_sigpipe() {
    // SAFETY: SIG_DFL is a valid disposition; the callers have started no other threads yet.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// The actor id an orchestrator hands out: `--id N`, or the number in the environment variable
/// named by `--id-from-env VAR` (Kubernetes' `JOB_COMPLETION_INDEX`, Slurm's `SLURM_PROCID`) plus
/// `--id-offset`.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct ActorId {
    /// Actor id (distinct per actor of a run; names its iceoryx2 node).
    #[arg(long, required_unless_present = "id_from_env", conflicts_with = "id_from_env")]
    pub id: Option<u32>,
    /// Take the actor id from this environment variable (e.g. JOB_COMPLETION_INDEX, SLURM_PROCID).
    #[arg(long, value_name = "VAR")]
    pub id_from_env: Option<String>,
    /// Added to the id read with --id-from-env (so remote actors follow the local ones).
    #[arg(long, default_value_t = 0, requires = "id_from_env")]
    pub id_offset: u32,
}

impl ActorId {
    pub fn resolve(&self) -> Result<u32, String> {
        if let Some(id) = self.id {
            return Ok(id);
        }
        let var = self.id_from_env.as_deref().unwrap_or_default();
        let v = std::env::var(var).map_err(|_| format!("--id-from-env {var}: the variable is not set"))?;
        let n: u32 = v
            .trim()
            .parse()
            .map_err(|_| format!("--id-from-env {var}: {v:?} is not an actor id (0..65535)"))?;
        n.checked_add(self.id_offset)
            .ok_or_else(|| format!("--id-from-env {var}: {n} + offset {} overflows", self.id_offset))
    }
}

/// A test that cannot run on this machine (no root, no Docker, no font) says so where CI shows
/// it: the reason goes to stdout and is appended to the file `$UBRL_SKIP_LOG`, which `.ci/run`
/// prints at the end (libtest hides a passing test's output). With `UBRL_REQUIRE_ALL=1` a skip
/// fails the test instead.
pub fn skip_test(test: &str, why: &str) {
    if std::env::var_os("UBRL_REQUIRE_ALL").is_some_and(|v| v == "1") {
        panic!("{test} cannot run here ({why}), and UBRL_REQUIRE_ALL=1 forbids skipping it");
    }
    println!("SKIPPED {test}: {why}");
    if let Some(p) = std::env::var_os("UBRL_SKIP_LOG") {
        use std::io::Write;
        let line = format!("SKIPPED {test}: {why}\n");
        let f = std::fs::OpenOptions::new().create(true).append(true).open(&p);
        if let Err(e) = f.and_then(|mut f| f.write_all(line.as_bytes())) {
            panic!("cannot record the skip in {}: {e}", std::path::Path::new(&p).display());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Ids {
        #[command(flatten)]
        id: ActorId,
    }

    #[test]
    fn actor_ids_from_a_flag_or_an_environment_variable() {
        assert_eq!(Ids::try_parse_from(["x", "--id", "3"]).unwrap().id.resolve(), Ok(3));
        assert!(Ids::try_parse_from(["x"]).is_err());
        assert!(Ids::try_parse_from(["x", "--id", "1", "--id-from-env", "V"]).is_err());
        // SAFETY (set_var): this test alone uses this variable name.
        unsafe { std::env::set_var("UBRL_TEST_ACTOR_INDEX", "4") };
        let ids = Ids::try_parse_from(["x", "--id-from-env", "UBRL_TEST_ACTOR_INDEX", "--id-offset", "2"]).unwrap();
        assert_eq!(ids.id.resolve(), Ok(6));
        unsafe { std::env::set_var("UBRL_TEST_ACTOR_INDEX", "four") };
        assert!(ids.id.resolve().unwrap_err().contains("not an actor id"));
        let unset = Ids::try_parse_from(["x", "--id-from-env", "UBRL_TEST_NO_SUCH_VAR"]).unwrap();
        assert!(unset.id.resolve().unwrap_err().contains("not set"));
    }
}
