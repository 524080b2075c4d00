//! The `posegnn.v1.Admin` service: the RPCs that change what the server serves, behind the
//! token. It sits above both of what it calls, so neither knows the other's RPC layer:
//! `ReloadMaps` goes to [`Reloader::reload`], `AddImages` and `RemoveImages` through
//! `service::update` (which swaps its result in with the reloader).

use std::sync::Arc;
use std::time::Instant;

use tonic::{Request, Response, Status};

use super::error::ServeError;
use super::grpc::Ready;
use super::maps::Outcome;
use super::proto;
use super::reload::Reloader;

/// The `posegnn.v1.Admin` service.
#[derive(Clone)]
pub struct Admin {
    reloader: Arc<Reloader>,
    enabled: bool,
}

impl Admin {
    /// The admin service; `enabled` only when the server has an auth token.
    pub fn new(reloader: Arc<Reloader>, enabled: bool) -> Self {
        Self { reloader, enabled }
    }
}

fn outcome_message(id: String, outcome: Outcome, ready: Option<&Ready>) -> proto::MapReload {
    use proto::map_reload::Outcome as P;
    let map_version = ready
        .and_then(|r| r.maps.get(&id))
        .map(|m| m.map.version().to_string())
        .unwrap_or_default();
    let (outcome, message, kept_previous) = match outcome {
        Outcome::Loaded => (P::Loaded, String::new(), false),
        Outcome::Updated => (P::Updated, String::new(), false),
        Outcome::Unchanged => (P::Unchanged, String::new(), false),
        Outcome::Removed => (P::Removed, String::new(), false),
        Outcome::Failed {
            reason,
            kept_previous,
        } => (P::Failed, reason, kept_previous),
    };
    proto::MapReload {
        map_id: id,
        outcome: outcome as i32,
        message,
        map_version,
        kept_previous,
    }
}

impl Admin {
    fn allowed(&self) -> Result<(), ServeError> {
        if self.enabled {
            Ok(())
        } else {
            Err(ServeError::PermissionDenied(
                "admin calls are off: start the server with an auth token (--auth-token-file or POSEGNN_AUTH_TOKEN) to enable them".into(),
            ))
        }
    }
}

/// Who a map's history says made a change through the service: the holder of the admin
/// token (the server knows one token, so it has one name).
const ADMIN: &str = "admin-token";

#[tonic::async_trait]
impl proto::admin_server::Admin for Admin {
    async fn add_images(
        &self,
        request: Request<tonic::Streaming<proto::AddImageRequest>>,
    ) -> Result<Response<proto::UpdateMapResponse>, Status> {
        self.allowed()?;
        let limits = *self.reloader.service.limits();
        let (metadata, _, stream) = request.into_parts();
        let (map_id, items) = super::update::collect(stream, &limits).await?;
        let map_id = super::grpc::routed_map_id(&metadata, &map_id)?;
        Ok(Response::new(
            self.reloader
                .add_images(map_id, items, ADMIN.into())
                .await?,
        ))
    }

    async fn remove_images(
        &self,
        request: Request<proto::RemoveImagesRequest>,
    ) -> Result<Response<proto::UpdateMapResponse>, Status> {
        self.allowed()?;
        let (metadata, _, mut body) = request.into_parts();
        body.map_id = super::grpc::routed_map_id(&metadata, &body.map_id)?;
        Ok(Response::new(
            self.reloader.remove_images(body, ADMIN.into()).await?,
        ))
    }

    async fn reload_maps(
        &self,
        _request: Request<proto::ReloadMapsRequest>,
    ) -> Result<Response<proto::ReloadMapsResponse>, Status> {
        self.allowed()?;
        let started = Instant::now();
        let outcomes = self.reloader.reload().await?;
        let ready = self.reloader.service.ready().ok();
        Ok(Response::new(proto::ReloadMapsResponse {
            maps: outcomes
                .into_iter()
                .map(|(id, o)| outcome_message(id, o, ready.as_deref()))
                .collect(),
            seconds: started.elapsed().as_secs_f64(),
        }))
    }
}
