//! What the four binaries (`actor`, `learner`, `replay`, `eval`) share on their command lines, in
//! one place: logging to stderr (`RUST_LOG`, default `info`), the default SIGPIPE disposition for
//! commands that only print, the bearer-token arguments (whose value never shows in `--help`), the
//! TLS flags of servers and clients, and the actor id an orchestrator hands out.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error("give --token or --token-file, not both")]
    TwoTokens,
    #[error("cannot read the token file {path}: {source}")]
    TokenFile { path: PathBuf, source: std::io::Error },
    #[error("the token {0} is empty")]
    EmptyToken(&'static str),
    #[error("{0} needs {1} too")]
    Pair(&'static str, &'static str),
    #[error(transparent)]
    Tls(#[from] proto::tls::TlsError),
}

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

/// `--token T` (or `UBRL_TOKEN`), or `--token-file F` (or `UBRL_TOKEN_FILE`: a mounted secret):
/// the bearer token a process presents to the services it calls and requires from its own clients.
/// A non-loopback server address needs one, and TLS unless `--insecure`.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct Token {
    /// Bearer token (or the environment variable UBRL_TOKEN): presented to the services this
    /// process calls, required from its own clients; needed for a non-loopback address.
    #[arg(long = "token", env = "UBRL_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Read the bearer token from this file (a mounted secret; one trailing newline is dropped).
    #[arg(long, env = "UBRL_TOKEN_FILE", value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// Allow the token to cross the network in clear text (no TLS) to or from a non-loopback
    /// address; logs a warning. Only for networks you trust entirely.
    #[arg(long)]
    pub insecure: bool,
}

impl Token {
    /// The token, from the flag, the environment or the file.
    pub fn resolve(&self) -> Result<Option<String>, CliError> {
        match (&self.token, &self.token_file) {
            (Some(_), Some(_)) => Err(CliError::TwoTokens),
            (Some(t), None) if t.is_empty() => Err(CliError::EmptyToken("given")),
            (Some(t), None) => Ok(Some(t.clone())),
            (None, Some(p)) => {
                let text = std::fs::read_to_string(p).map_err(|source| CliError::TokenFile {
                    path: p.clone(),
                    source,
                })?;
                let t = text.strip_suffix('\n').unwrap_or(&text);
                let t = t.strip_suffix('\r').unwrap_or(t);
                if t.is_empty() {
                    return Err(CliError::EmptyToken("file"));
                }
                Ok(Some(t.to_string()))
            }
            (None, None) => Ok(None),
        }
    }
}

/// A server's TLS identity: `--tls-cert` and `--tls-key` (PEM), both or neither.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct TlsServer {
    /// Serve TLS with this certificate chain (PEM, leaf first); needs --tls-key.
    #[arg(long, env = "UBRL_TLS_CERT", value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// The certificate's private key (PEM).
    #[arg(long, env = "UBRL_TLS_KEY", value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
}

impl TlsServer {
    /// The loaded identity, if TLS is asked for.
    pub fn load(&self) -> Result<Option<proto::tls::ServerTls>, CliError> {
        match (&self.tls_cert, &self.tls_key) {
            (Some(c), Some(k)) => Ok(Some(proto::tls::ServerTls::load(c, k)?)),
            (None, None) => Ok(None),
            (Some(_), None) => Err(CliError::Pair("--tls-cert", "--tls-key")),
            (None, Some(_)) => Err(CliError::Pair("--tls-key", "--tls-cert")),
        }
    }
}

/// A client's TLS trust anchor: `--tls-ca` (PEM); given, every call goes over TLS.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct TlsClient {
    /// Call servers over TLS, trusting certificates signed by this CA (PEM).
    #[arg(long, env = "UBRL_TLS_CA", value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
}

impl TlsClient {
    /// The client link: `token`'s token, this trust anchor, `token`'s `--insecure`.
    pub fn link(&self, token: &Token) -> Result<proto::rpc::Link, CliError> {
        Ok(proto::rpc::Link {
            token: token.resolve()?,
            tls: self.tls_ca.as_deref().map(proto::tls::ClientTls::load).transpose()?,
            insecure: token.insecure,
        })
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

    #[test]
    fn the_token_comes_from_a_file_without_its_newline() {
        let dir = std::env::temp_dir().join(format!("ubrl-cli-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("token");
        std::fs::write(&f, "sesame\n").unwrap();
        let p = Probe::try_parse_from(["probe", "--token-file", f.to_str().unwrap()]).unwrap();
        assert_eq!(p.auth.resolve().unwrap().as_deref(), Some("sesame"));
        let both = Probe::try_parse_from(["probe", "--token", "x", "--token-file", f.to_str().unwrap()]).unwrap();
        assert!(matches!(both.auth.resolve(), Err(CliError::TwoTokens)));
        std::fs::write(&f, "\n").unwrap();
        assert!(matches!(p.auth.resolve(), Err(CliError::EmptyToken(_))));
        let gone = Probe::try_parse_from(["probe", "--token-file", "/nonexistent/token"]).unwrap();
        assert!(gone
            .auth
            .resolve()
            .unwrap_err()
            .to_string()
            .contains("/nonexistent/token"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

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
