//! Every way a request can fail, and the one table that maps each to a gRPC status code.

use tonic::{Code, Status};

use crate::image::ImageError;
use crate::index::IndexError;
use crate::map::MapError;

/// Why a request was not answered with a pose.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServeError {
    /// The request itself is wrong: empty, undecodable or oversized image, bad raw dimensions,
    /// bad k.
    #[error("{0}")]
    InvalidArgument(String),
    /// No such map.
    #[error("{0}")]
    NotFound(String),
    /// Every slot of the request queue is taken.
    #[error("the request queue is full ({0} requests in flight); retry with backoff")]
    Overloaded(usize),
    /// Lower-priority work (a map update's images) found the model queues busy.
    #[error("busy: {0}")]
    Busy(String),
    /// The server is loading its maps or shutting down.
    #[error("{0}")]
    Unavailable(String),
    /// The call carries no valid bearer token.
    #[error("unauthenticated: {0}")]
    Unauthenticated(String),
    /// The call is authenticated but not allowed (admin RPCs on a server without a token).
    #[error("permission denied: {0}")]
    PermissionDenied(String),
    /// A reload could not read the maps at all; the previous maps are still served.
    #[error("reload failed, the previous maps are still served: {0}")]
    ReloadFailed(String),
    /// A call carries more than the server takes at once (images or bytes of an update).
    #[error("too large: {0}")]
    TooLarge(String),
    /// The request is valid but the map's state refuses it (removing too many images).
    #[error("{0}")]
    FailedPrecondition(String),
    /// Another process holds the map's writer lease (`map::lease`): the message names it.
    #[error("aborted: {0}")]
    Aborted(String),
    /// The client's deadline passed before the pose was computed.
    #[error("the deadline passed before the pose was computed")]
    DeadlineExceeded,
    /// A bug; the server keeps serving.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServeError {
    /// The status code of each error kind: the one place this mapping is written.
    pub fn code(&self) -> Code {
        match self {
            Self::InvalidArgument(_) => Code::InvalidArgument,
            Self::NotFound(_) => Code::NotFound,
            Self::Overloaded(_) | Self::Busy(_) => Code::ResourceExhausted,
            Self::Unavailable(_) => Code::Unavailable,
            Self::Unauthenticated(_) => Code::Unauthenticated,
            Self::PermissionDenied(_) => Code::PermissionDenied,
            Self::ReloadFailed(_) | Self::FailedPrecondition(_) => Code::FailedPrecondition,
            Self::TooLarge(_) => Code::ResourceExhausted,
            Self::Aborted(_) => Code::Aborted,
            Self::DeadlineExceeded => Code::DeadlineExceeded,
            Self::Internal(_) => Code::Internal,
        }
    }
}

impl From<ServeError> for Status {
    fn from(e: ServeError) -> Self {
        Status::new(e.code(), e.to_string())
    }
}

impl From<crate::map::lease::LeaseError> for ServeError {
    fn from(e: crate::map::lease::LeaseError) -> Self {
        use crate::map::lease::LeaseError;
        match e {
            LeaseError::Held { .. } | LeaseError::Lost(_) => Self::Aborted(e.to_string()),
            LeaseError::Io { .. } => Self::Internal(e.to_string()),
        }
    }
}

impl From<ImageError> for ServeError {
    fn from(e: ImageError) -> Self {
        match e {
            // Building the input tensor of a valid image cannot fail but for a bug.
            ImageError::Tensor(_) | ImageError::Resize(_) => Self::Internal(e.to_string()),
            _ => Self::InvalidArgument(format!("image: {e}")),
        }
    }
}

impl From<MapError> for ServeError {
    fn from(e: MapError) -> Self {
        match e {
            MapError::BadK { .. } => Self::InvalidArgument(e.to_string()),
            // The backbone produced a non-finite feature: the image is the likelier cause
            // than the map, and the client can do something about it.
            MapError::Index(IndexError::NotFinite) => {
                Self::InvalidArgument(format!("the image gives a non-finite feature vector: {e}"))
            }
            _ => Self::Internal(e.to_string()),
        }
    }
}

impl From<crate::map::update::UpdateError> for ServeError {
    fn from(e: crate::map::update::UpdateError) -> Self {
        use crate::map::update::UpdateError as U;
        match e {
            U::Invalid { .. } => Self::InvalidArgument(e.to_string()),
            U::Unsupported(m) => Self::FailedPrecondition(m),
            U::Map(m) => m.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_has_its_code() {
        let cases = [
            (
                ServeError::InvalidArgument("x".into()),
                Code::InvalidArgument,
            ),
            (ServeError::NotFound("x".into()), Code::NotFound),
            (
                ServeError::Unauthenticated("x".into()),
                Code::Unauthenticated,
            ),
            (ServeError::Overloaded(3), Code::ResourceExhausted),
            (ServeError::Busy("x".into()), Code::ResourceExhausted),
            (
                ServeError::PermissionDenied("x".into()),
                Code::PermissionDenied,
            ),
            (
                ServeError::ReloadFailed("x".into()),
                Code::FailedPrecondition,
            ),
            (ServeError::Unavailable("x".into()), Code::Unavailable),
            (ServeError::TooLarge("x".into()), Code::ResourceExhausted),
            (
                ServeError::FailedPrecondition("x".into()),
                Code::FailedPrecondition,
            ),
            (ServeError::DeadlineExceeded, Code::DeadlineExceeded),
            (ServeError::Internal("x".into()), Code::Internal),
        ];
        for (e, code) in cases {
            let status = Status::from(e.clone());
            assert_eq!(status.code(), code, "{e}");
            assert_eq!(status.message(), e.to_string());
        }
        assert_eq!(
            ServeError::from(ImageError::Empty).code(),
            Code::InvalidArgument
        );
        assert_eq!(
            ServeError::from(MapError::BadK { k: 0, max: 3 }).code(),
            Code::InvalidArgument
        );
    }
}
