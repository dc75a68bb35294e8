//! Counting refused calls at the edge of a gRPC server: a wrapper around any tonic service that
//! looks at each response's `grpc-status` and counts the refusals by code, whatever refused them
//! (the auth interceptor, tonic's message-size limit, an unknown method, the handler's own checks).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use tonic::codegen::{http, BoxFuture, Service};
use tonic::server::NamedService;
use tonic::Code;

/// The codes that mean "this call was refused" (not "try again later" or success).
pub const REFUSAL_CODES: [Code; 6] = [
    Code::InvalidArgument,
    Code::OutOfRange,
    Code::Unauthenticated,
    Code::PermissionDenied,
    Code::ResourceExhausted,
    Code::Unimplemented,
];

/// Refusals so far, one counter per [`REFUSAL_CODES`] entry; shared by clones.
#[derive(Clone, Debug, Default)]
pub struct Refusals(Arc<[AtomicU64; REFUSAL_CODES.len()]>);

impl Refusals {
    /// Count a response status (as its decimal code); anything not a refusal is ignored.
    pub fn observe(&self, code: i32) {
        if let Some(k) = REFUSAL_CODES.iter().position(|c| *c as i32 == code) {
            self.0[k].fetch_add(1, Ordering::Relaxed);
        }
    }

    /// `(snake_case code name, count)` for every refusal code, zeros included.
    pub fn by_code(&self) -> Vec<(String, u64)> {
        REFUSAL_CODES
            .iter()
            .zip(self.0.iter())
            .map(|(c, n)| (snake(*c), n.load(Ordering::Relaxed)))
            .collect()
    }
}

fn snake(c: Code) -> String {
    let s = format!("{c:?}");
    let mut out = String::new();
    for (i, ch) in s.chars().enumerate() {
        if ch.is_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(ch.to_ascii_lowercase());
    }
    out
}

/// `inner` with every refused call counted into `refusals`.
#[derive(Clone)]
pub struct CountRefusals<S> {
    inner: S,
    refusals: Refusals,
}

impl<S> CountRefusals<S> {
    pub fn new(inner: S, refusals: Refusals) -> Self {
        CountRefusals { inner, refusals }
    }
}

impl<S, B, RB> Service<http::Request<B>> for CountRefusals<S>
where
    S: Service<http::Request<B>, Response = http::Response<RB>>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = BoxFuture<S::Response, S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let (fut, refusals) = (self.inner.call(req), self.refusals.clone());
        Box::pin(async move {
            let resp = fut.await?;
            // A refusal is answered before any message: the status sits in the headers
            // ("trailers-only"); a stream that fails later carries it in trailers instead.
            let code = resp
                .headers()
                .get("grpc-status")
                .and_then(|v| v.to_str().ok()?.parse().ok());
            if let Some(code) = code {
                refusals.observe(code);
            }
            Ok(resp)
        })
    }
}

impl<S: NamedService> NamedService for CountRefusals<S> {
    const NAME: &'static str = S::NAME;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_refusals_only_by_code_name() {
        let r = Refusals::default();
        for code in [
            Code::OutOfRange,
            Code::OutOfRange,
            Code::Ok,
            Code::Unavailable,
            Code::Unauthenticated,
        ] {
            r.observe(code as i32);
        }
        r.observe(999);
        let m: std::collections::BTreeMap<_, _> = r.by_code().into_iter().collect();
        assert_eq!(m["out_of_range"], 2);
        assert_eq!(m["unauthenticated"], 1);
        assert_eq!(m["invalid_argument"], 0);
        assert_eq!(m.values().sum::<u64>(), 3);
        assert_eq!(m.len(), REFUSAL_CODES.len());
    }
}
