//! Optional bearer-token authentication for the relocalizer (health stays open so probes need
//! no secret; reflection stays open: it only describes the schema).

use sha2::{Digest, Sha256};
use tonic::{Request, Status};

/// Checks `authorization: Bearer <token>` against the configured token, if there is one.
#[derive(Clone)]
pub struct BearerAuth {
    /// SHA-256 of the expected token; `None` lets every request through.
    expected: Option<[u8; 32]>,
}

impl BearerAuth {
    /// Requires `token` on every call; `None` turns authentication off.
    pub fn new(token: Option<&str>) -> Self {
        Self {
            expected: token.map(digest),
        }
    }

    /// The interceptor: UNAUTHENTICATED for a missing or wrong token.
    pub fn check(&self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else {
            return Ok(req);
        };
        let given = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .ok_or_else(|| {
                Status::from(super::ServeError::Unauthenticated(
                    "missing `authorization: Bearer <token>` metadata".into(),
                ))
            })?;
        // Comparing fixed-length digests with every byte visited: the time taken says nothing
        // about how much of a guess was right, nor how long the token is.
        let d = digest(given);
        let diff = d
            .iter()
            .zip(expected)
            .fold(0u8, |acc, (a, b)| acc | (a ^ b));
        if diff == 0 {
            Ok(req)
        } else {
            Err(super::ServeError::Unauthenticated("wrong token".into()).into())
        }
    }
}

fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(header: Option<&str>) -> Request<()> {
        let mut r = Request::new(());
        if let Some(h) = header {
            r.metadata_mut().insert("authorization", h.parse().unwrap());
        }
        r
    }

    #[test]
    fn only_the_right_bearer_token_passes() {
        let auth = BearerAuth::new(Some("s3cret"));
        assert!(auth.check(with(Some("Bearer s3cret"))).is_ok());
        for bad in [
            None,
            Some("Bearer s3cre"),
            Some("Bearer s3cret "),
            Some("s3cret"),
            Some("Basic s3cret"),
        ] {
            let err = auth.check(with(bad)).unwrap_err();
            assert_eq!(err.code(), tonic::Code::Unauthenticated, "{bad:?}");
        }
        assert!(BearerAuth::new(None).check(with(None)).is_ok());
    }

    /// The timing check behind "no timing difference": run with
    /// `cargo test --release --lib timing -- --ignored --nocapture`.
    #[test]
    #[ignore = "a measurement, not a check: prints ns per call"]
    fn timing_of_right_and_wrong_tokens() {
        let token = "0123456789abcdef0123456789abcdef";
        let auth = BearerAuth::new(Some(token));
        let cases = [
            ("right", token.to_string()),
            ("first byte wrong", format!("X{}", &token[1..])),
            ("last byte wrong", format!("{}X", &token[..token.len() - 1])),
            ("shorter", token[..8].to_string()),
            ("longer", format!("{token}{token}")),
        ];
        let n = 200_000;
        for round in 0..3 {
            for (name, t) in &cases {
                let header = format!("Bearer {t}");
                let start = std::time::Instant::now();
                for _ in 0..n {
                    let _ = std::hint::black_box(auth.check(with(Some(&header))));
                }
                let ns = start.elapsed().as_nanos() as f64 / n as f64;
                println!("round {round} {name:>17}: {ns:.0} ns per call");
            }
        }
    }
}
