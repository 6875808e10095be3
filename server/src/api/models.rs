//! `prr.v1.Models`: thin handlers over the model registry (`serving::registry`).
use std::sync::Arc;

use prr_proto::v1 as pb;
use prr_proto::v1::models_server::Models;
use tonic::{Request, Response, Status};

use crate::api::convert::models::Manifest;
use crate::api::convert::required;
use crate::serving::registry::Registry;
use crate::serving::repository::Mirror;

/// The Models service. Its calls act on this daemon alone: each serving replica of a shared
/// repository loads and unloads on its own.
pub struct ModelsApi {
    /// The served models.
    pub registry: Arc<Registry>,
    /// The mirror of an object-store repository, which ReloadModel polls first.
    pub mirror: Option<Arc<Mirror>>,
}

fn name_of(name: String) -> Result<String, Status> {
    Ok(required("name", name)?)
}

#[tonic::async_trait]
impl Models for ModelsApi {
    async fn list_models(
        &self,
        _request: Request<pb::ListModelsRequest>,
    ) -> Result<Response<pb::ListModelsResponse>, Status> {
        Ok(Response::new((&*self.registry.snapshot()).into()))
    }

    async fn get_model(&self, request: Request<pb::GetModelRequest>) -> Result<Response<pb::GetModelResponse>, Status> {
        let r = request.into_inner();
        let name = name_of(r.name)?;
        let registry = &self.registry;
        let model = registry.resolve(&name, r.version)?;
        let latest = registry.resolve(&name, 0).is_ok_and(|l| l.version() == model.version());
        Ok(Response::new(Manifest { model: &model, latest }.into()))
    }

    async fn load_model(&self, request: Request<pb::LoadModelRequest>) -> Result<Response<pb::ModelStatus>, Status> {
        let r = request.into_inner();
        let status = self.registry.load(&name_of(r.name)?, r.version).await?;
        Ok(Response::new(status.into()))
    }

    async fn unload_model(
        &self,
        request: Request<pb::UnloadModelRequest>,
    ) -> Result<Response<pb::ModelStatus>, Status> {
        let r = request.into_inner();
        let status = self.registry.unload(&name_of(r.name)?, r.version).await?;
        Ok(Response::new(status.into()))
    }

    async fn reload_model(
        &self,
        request: Request<pb::ReloadModelRequest>,
    ) -> Result<Response<pb::ReloadModelResponse>, Status> {
        let r = request.into_inner();
        let name = (!r.name.is_empty()).then_some(r.name);
        if let Some(mirror) = &self.mirror {
            mirror.sync().await.map_err(|e| Status::unavailable(format!("cannot poll the model repository: {e}")))?;
        }
        let statuses = self.registry.rescan(name.as_deref()).await?;
        Ok(Response::new(pb::ReloadModelResponse { models: statuses.into_iter().map(Into::into).collect() }))
    }
}
