//! The network flags every server and client shares, beside the links they configure: the bearer
//! token (whose value never shows in `--help`), a server's TLS identity and a client's trust anchor.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum ArgsError {
    #[error("give --token or --token-file, not both")]
    TwoTokens,
    #[error("cannot read the token file {path}: {source}")]
    TokenFile { path: PathBuf, source: std::io::Error },
    #[error("the token {0} is empty")]
    EmptyToken(&'static str),
    #[error("{0} needs {1} too")]
    Pair(&'static str, &'static str),
    #[error(transparent)]
    Tls(#[from] crate::tls::TlsError),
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
    pub fn resolve(&self) -> Result<Option<String>, ArgsError> {
        match (&self.token, &self.token_file) {
            (Some(_), Some(_)) => Err(ArgsError::TwoTokens),
            (Some(t), None) if t.is_empty() => Err(ArgsError::EmptyToken("given")),
            (Some(t), None) => Ok(Some(t.clone())),
            (None, Some(p)) => {
                let text = std::fs::read_to_string(p).map_err(|source| ArgsError::TokenFile {
                    path: p.clone(),
                    source,
                })?;
                let t = text.strip_suffix('\n').unwrap_or(&text);
                let t = t.strip_suffix('\r').unwrap_or(t);
                if t.is_empty() {
                    return Err(ArgsError::EmptyToken("file"));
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
    pub fn load(&self) -> Result<Option<crate::tls::ServerTls>, ArgsError> {
        match (&self.tls_cert, &self.tls_key) {
            (Some(c), Some(k)) => Ok(Some(crate::tls::ServerTls::load(c, k)?)),
            (None, None) => Ok(None),
            (Some(_), None) => Err(ArgsError::Pair("--tls-cert", "--tls-key")),
            (None, Some(_)) => Err(ArgsError::Pair("--tls-key", "--tls-cert")),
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
    pub fn link(&self, token: &Token) -> Result<crate::rpc::Link, ArgsError> {
        Ok(crate::rpc::Link {
            token: token.resolve()?,
            tls: self.tls_ca.as_deref().map(crate::tls::ClientTls::load).transpose()?,
            insecure: token.insecure,
        })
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
        assert!(matches!(both.auth.resolve(), Err(ArgsError::TwoTokens)));
        std::fs::write(&f, "\n").unwrap();
        assert!(matches!(p.auth.resolve(), Err(ArgsError::EmptyToken(_))));
        let gone = Probe::try_parse_from(["probe", "--token-file", "/nonexistent/token"]).unwrap();
        assert!(gone
            .auth
            .resolve()
            .unwrap_err()
            .to_string()
            .contains("/nonexistent/token"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
