//! The `hint.planner.v1.Planner` handlers: each checks the caller's credentials for its method's
//! scope and hands the work to admission ([`super::admission`]).
//!
//! A PlanStream checks the caller's credentials again at every message (a token revoked by a
//! reload is refused on its stream's next message, UNAUTHENTICATED, and the stream ends),
//! answers a request's own error in the stream (`PlanResponse.error`) and goes on, and ends with
//! UNAVAILABLE once the server drains.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use hint_engine::planner::PlannerKind;
use hint_proto::v1 as pb;
use hint_proto::{PlannerRpc, PlannerServer};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Code, Request, Response, Status, Streaming};

use super::auth::{Identity, Scope};
use super::capture::ReportOutcome;
use super::{Shared, convert, metrics};

/// The `hint.planner.v1.Planner` implementation.
pub(super) struct PlannerService {
    pub(super) shared: Arc<Shared>,
}

impl PlannerService {
    /// The tonic service, with the message size limits.
    pub(super) fn server(shared: Arc<Shared>) -> PlannerServer<Self> {
        let limit = shared.config.max_message_bytes;
        PlannerServer::new(Self { shared })
            .max_decoding_message_size(limit)
            .max_encoding_message_size(limit)
    }
}

impl Shared {
    /// Checks a request's credentials against `scope`.
    fn authorize(
        &self,
        metadata: &tonic::metadata::MetadataMap,
        peer: Option<std::net::SocketAddr>,
        scope: Scope,
    ) -> Result<Identity, Status> {
        self.credentials.load().authorize(metadata, scope, peer).inspect_err(|s| {
            metrics::rejected(if s.code() == Code::Unauthenticated {
                "unauthenticated"
            } else {
                "permission_denied"
            });
        })
    }

    fn authorize_request<T>(&self, request: &Request<T>, scope: Scope) -> Result<Identity, Status> {
        self.authorize(request.metadata(), request.remote_addr(), scope)
    }
}

/// The caller's `grpc-timeout`, clamped ([`super::admission::MAX_TIMEOUT`]).
fn timeout_of<T>(req: &Request<T>) -> Option<Duration> {
    req.metadata()
        .get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(convert::parse_grpc_timeout)
}

/// Whether a request's error leaves its stream open: the request's own fault or the server's
/// load, not the stream's credentials or the server going away.
fn ends_stream(code: Code) -> bool {
    matches!(
        code,
        Code::Unauthenticated | Code::PermissionDenied | Code::Unavailable | Code::Internal
    )
}

/// A robot's serving profile on the wire.
fn profile_of(r: &hint_engine::models::RobotModel) -> pb::ServingProfile {
    let p = &r.profile;
    let m = r.mppi();
    pb::ServingProfile {
        reward_preset: match p.reward.preset {
            hint_format::profile::RewardPreset::GoalHeading => "goal-heading",
            hint_format::profile::RewardPreset::GoalAngle => "goal-angle",
            hint_format::profile::RewardPreset::NoGoal => "no-goal",
        }
        .into(),
        weights: p.reward.weights().into_iter().map(|(n, v)| (n.to_string(), v)).collect(),
        mirror: p.views.mirror,
        zoom: p.views.zoom,
        horizon_blocks: p.horizon.blocks as u32,
        block_perception: p.block_perception().unwrap_or_default().into(),
        mppi: Some(pb::MppiParams {
            samples: m.samples as u32,
            noise: m.noise,
            temperature: m.temperature,
            smoothing: m.smoothing,
            iterations: m.iterations as u32,
        }),
    }
}

type PlanStreamOut = Pin<Box<dyn Stream<Item = Result<pb::PlanResponse, Status>> + Send>>;

#[tonic::async_trait]
impl PlannerRpc for PlannerService {
    async fn plan(
        &self,
        request: Request<pb::PlanRequest>,
    ) -> Result<Response<pb::PlanResponse>, Status> {
        let identity = self.shared.authorize_request(&request, Scope::Plan)?;
        let timeout = timeout_of(&request);
        self.shared.plan(&identity, request.into_inner(), timeout).await.map(Response::new)
    }

    type PlanStreamStream = PlanStreamOut;

    async fn plan_stream(
        &self,
        request: Request<Streaming<pb::PlanRequest>>,
    ) -> Result<Response<Self::PlanStreamStream>, Status> {
        self.shared.authorize_request(&request, Scope::Plan)?;
        let metadata = request.metadata().clone();
        let peer = request.remote_addr();
        let mut incoming = request.into_inner();
        let (tx, rx) = mpsc::channel(4);
        let shared = self.shared.clone();
        let mut draining = shared.draining.subscribe();
        tokio::spawn(async move {
            loop {
                let next = tokio::select! {
                    next = incoming.next() => Some(next),
                    _ = draining.wait_for(|d| *d) => None,
                };
                let Some(next) = next else {
                    let _ = tx
                        .send(Err(Status::unavailable("the server is shutting down; reconnect")))
                        .await;
                    break;
                };
                let Some(next) = next else { break };
                let reply = match next {
                    // Each message is planned under the credentials in force when it arrives.
                    Ok(req) => match shared.authorize(&metadata, peer, Scope::Plan) {
                        Ok(identity) => {
                            let id = req.request_id.clone();
                            match shared.plan(&identity, req, None).await {
                                Err(s) if !ends_stream(s.code()) => {
                                    Ok(convert::stream_error(&s, id))
                                }
                                other => other,
                            }
                        }
                        Err(s) => Err(s),
                    },
                    Err(status) => Err(status),
                };
                let ended = reply.is_err();
                if tx.send(reply).await.is_err() || ended {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn list_robots(
        &self,
        request: Request<pb::ListRobotsRequest>,
    ) -> Result<Response<pb::ListRobotsResponse>, Status> {
        self.shared.authorize_request(&request, Scope::Plan)?;
        let s = self.shared.served.load();
        let m = &s.models;
        let p = &m.perception_manifest;
        let c = &self.shared.config;
        Ok(Response::new(pb::ListRobotsResponse {
            perception: Some(pb::PerceptionInfo {
                name: p.name.clone(),
                version: p.version.clone(),
                horizon: m.perception.horizon as u32,
                image_height: m.perception.image_hw[0] as u32,
                image_width: m.perception.image_hw[1] as u32,
                image_channels: 3,
                stack_previous: m.perception.in_channels == 6,
            }),
            robots: m
                .robots
                .values()
                .map(|r| pb::RobotInfo {
                    robot: r.robot.clone(),
                    version: r.manifest.version.clone(),
                    horizon: r.horizon(PlannerKind::HintMppi) as u32,
                    dt: r.manifest.dt.unwrap_or(0.0),
                    action_names: r.manifest.action_names.clone(),
                    action_low: r.dynamics.action_low.clone(),
                    action_high: r.dynamics.action_high.clone(),
                    state_names: r.manifest.state_names.clone(),
                    backend: s.backend_for(r, r.in_blocks(PlannerKind::HintMppi)),
                    turning: r.dynamics.turning.to_vec(),
                    profile: Some(profile_of(r)),
                })
                .collect(),
            limits: Some(pb::Limits {
                max_samples: c.max_samples as u32,
                max_iterations: c.max_iterations as u32,
                max_batch: c.max_batch as u32,
                max_message_bytes: c.max_message_bytes as u32,
            }),
            backend: s.evaluator.backend(),
        }))
    }

    async fn report(
        &self,
        request: Request<Streaming<pb::StepReport>>,
    ) -> Result<Response<pb::ReportSummary>, Status> {
        let identity = self.shared.authorize_request(&request, Scope::Plan)?;
        let Some(capture) = self.shared.capture.clone() else {
            return Err(Status::failed_precondition(
                "this server keeps no record of its plans (started without --capture): reports \
                 are not taken",
            ));
        };
        let mut incoming = request.into_inner();
        let mut summary = pb::ReportSummary::default();
        let mut draining = self.shared.draining.subscribe();
        loop {
            let next = tokio::select! {
                next = incoming.next() => next,
                _ = draining.wait_for(|d| *d) => break,
            };
            let Some(next) = next else { break };
            let step = next?;
            match capture.report(&identity.key, step) {
                ReportOutcome::Accepted => summary.accepted += 1,
                ReportOutcome::Uncaptured => summary.uncaptured += 1,
                ReportOutcome::Unknown => summary.unknown += 1,
                ReportOutcome::Invalid => summary.invalid += 1,
                ReportOutcome::Denied => {
                    return Err(Status::permission_denied(format!(
                        "a report on a plan '{}' did not ask for; a robot reports only on its \
                         own plans",
                        convert::shown(&identity.name)
                    )));
                }
            }
        }
        Ok(Response::new(summary))
    }

    async fn shadow(
        &self,
        request: Request<pb::ShadowRequest>,
    ) -> Result<Response<pb::ShadowReport>, Status> {
        self.shared.authorize_request(&request, Scope::Admin)?;
        match &self.shared.shadow {
            Some(s) => Ok(Response::new(s.report())),
            None => Err(Status::failed_precondition(
                "no shadow candidate: start the server with --capture DIR --shadow REPO",
            )),
        }
    }

    async fn promote(
        &self,
        request: Request<pb::PromoteRequest>,
    ) -> Result<Response<pb::PromoteResponse>, Status> {
        let who = self.shared.authorize_request(&request, Scope::Admin)?;
        tracing::info!(identity = %who.name, "promotion requested over gRPC");
        self.shared.promote().await.map(Response::new)
    }

    async fn reload(
        &self,
        request: Request<pb::ReloadRequest>,
    ) -> Result<Response<pb::ReloadResponse>, Status> {
        let who = self.shared.authorize_request(&request, Scope::Admin)?;
        tracing::info!(identity = %who.name, "reload requested over gRPC");
        self.shared.reload().await.map(Response::new).map_err(|e| {
            Status::failed_precondition(format!("reload refused, the old models keep serving: {e}"))
        })
    }
}
