//! The client side the tools share (`posegnn-load`, `posegnn-ros2`): a relocalizer client over
//! an endpoint from the TLS flags, with the bearer token on every call.

use super::proto::relocalizer_client::RelocalizerClient;
use super::tls::{ClientTls, TlsError};
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

/// A relocalizer client whose calls carry the token, if one was given.
pub type Client = RelocalizerClient<InterceptedService<Channel, Headers>>;

/// Adds `authorization: Bearer <token>` and the routing header `x-posegnn-map` to every call.
#[derive(Clone)]
pub struct Headers {
    token: Option<MetadataValue<Ascii>>,
    map: Option<MetadataValue<Ascii>>,
}

impl Headers {
    /// The interceptor for `token` (None: calls go without one); refused when the token cannot
    /// be a gRPC header value.
    pub fn new(token: Option<&str>) -> Result<Headers, ClientError> {
        let token = token
            .map(|t| format!("Bearer {t}").parse())
            .transpose()
            .map_err(|_| ClientError::Token)?;
        Ok(Headers { token, map: None })
    }

    /// Also names `map` in the routing header (a gateway routes the call to the pods serving
    /// it); an empty id sends no header.
    pub fn with_map(mut self, map: &str) -> Result<Headers, ClientError> {
        self.map = (!map.is_empty())
            .then(|| map.parse())
            .transpose()
            .map_err(|_| ClientError::MapId(map.to_string()))?;
        Ok(self)
    }
}

impl tonic::service::Interceptor for Headers {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(t) = &self.token {
            req.metadata_mut().insert("authorization", t.clone());
        }
        if let Some(m) = &self.map {
            req.metadata_mut()
                .insert(super::grpc::MAP_HEADER, m.clone());
        }
        Ok(req)
    }
}

/// Why a client could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The TLS flags.
    #[error(transparent)]
    Tls(#[from] TlsError),
    /// A token with bytes a header cannot carry.
    #[error("the token is not valid in a gRPC header")]
    Token,
    /// A map id a header cannot carry.
    #[error("the map id {0:?} is not valid in a gRPC header")]
    MapId(String),
}

/// A client of `target` whose connection is made on the first call and remade after a failure,
/// so a server that is down at start or restarts later is reached when it is back.
pub fn lazy(
    target: &str,
    tls: &ClientTls,
    token: Option<&str>,
    map: &str,
) -> Result<Client, ClientError> {
    let channel = tls.endpoint(target)?.connect_lazy();
    Ok(with_headers(channel, Headers::new(token)?.with_map(map)?))
}

/// A client over `channel` with `headers` on every call and the tools' message size limits.
pub fn with_headers(channel: Channel, headers: Headers) -> Client {
    RelocalizerClient::with_interceptor(channel, headers)
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20)
}
