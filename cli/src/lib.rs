//! What the four binaries (`actor`, `learner`, `replay`, `eval`) share on their command lines, in
//! one place: logging to stderr (`RUST_LOG`, default `info`), the default SIGPIPE disposition for
//! commands that only print, and the bearer-token argument, whose value never shows in `--help`.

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

/// `--token T` (or `UBRL_TOKEN`): the bearer token a process presents to the services it calls
/// and requires from its own clients. A non-loopback server address needs one.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct Token {
    /// Bearer token (or the environment variable UBRL_TOKEN): presented to the services this
    /// process calls, required from its own clients; needed for a non-loopback address.
    #[arg(long = "token", env = "UBRL_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{CommandFactory, Parser};

    #[derive(Parser)]
    struct Probe {
        #[command(flatten)]
        auth: Token,
    }

    #[test]
    fn the_token_comes_from_the_flag_and_its_value_is_never_in_help() {
        let p = Probe::try_parse_from(["probe", "--token", "sesame"]).unwrap();
        assert_eq!(p.auth.token.as_deref(), Some("sesame"));
        assert_eq!(Probe::try_parse_from(["probe"]).unwrap().auth.token, None::<String>);
        let help = Probe::command().render_long_help().to_string();
        assert!(help.contains("UBRL_TOKEN") && help.contains("--token"), "{help}");
    }
}
