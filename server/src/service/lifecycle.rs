//! Serving and stopping: the listeners, the lanes' batcher threads, and a shutdown with a
//! deadline.
//!
//! On the shutdown signal (SIGTERM, ctrl-c, [`super::LocalServer::stop`]) the server stops
//! accepting, sends every connection HTTP/2's GOAWAY, reports NOT_SERVING on health, ends every
//! open stream (PlanStream, health Watch, reflection) with UNAVAILABLE after its current
//! message, closes connections that hold no stream, and answers every admitted plan. What is
//! still open `drain_timeout` later is cut, logged with how many connections and streams it
//! held, and the server returns: an idle connection, an open stream or a TLS handshake that
//! never finishes cannot keep it up.

use std::sync::Arc;
use std::time::{Duration, Instant};

use hint_proto::PlannerServer;
use tokio::net::TcpListener;
use tonic::transport::server::TcpIncoming;

use super::batcher::{self, Batching};
use super::conn::{Incoming, TrackStreamsLayer};
use super::cost::Lane;
use super::handlers::PlannerService;
use super::threads;
use super::{Server, ServerError, metrics};

/// The sockets [`Server::run_with`] serves.
pub struct Listeners {
    /// The planning service (and health, reflection).
    pub grpc: TcpListener,
    /// `GET /metrics` (internal: identity names are in it).
    pub metrics: Option<TcpListener>,
    /// Plaintext gRPC health only.
    pub health: Option<TcpListener>,
}

impl Server {
    /// Serves on `listener` (and `GET /metrics` on `metrics`, if given) until `shutdown`
    /// completes; then drains (module docs) and returns.
    ///
    /// # Errors
    /// [`ServerError`] if serving fails.
    pub async fn run(
        self,
        listener: TcpListener,
        metrics_listener: Option<TcpListener>,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServerError> {
        self.run_with(
            Listeners { grpc: listener, metrics: metrics_listener, health: None },
            shutdown,
        )
        .await
    }

    /// [`Server::run`] with every listener: the service (TLS when configured), metrics, and a
    /// plaintext port serving gRPC health alone (for orchestrators' probes, which cannot do
    /// TLS; it answers nothing else).
    ///
    /// # Errors
    /// [`ServerError`] if serving fails.
    pub async fn run_with(
        self,
        listeners: Listeners,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServerError> {
        let (interactive_rx, bulk_rx) = self
            .receivers
            .lock()
            .ok()
            .and_then(|mut r| r.take())
            .ok_or_else(|| ServerError::Config("server already ran".into()))?;
        let shared = self.shared.clone();
        let c = &self.config;
        let batching = Batching {
            max_batch: c.max_batch,
            delay: c.max_queue_delay,
            gap: c.batch_gap,
            min_samples: c.min_samples,
        };
        let interactive = {
            let stats = shared.interactive.clone();
            std::thread::Builder::new()
                .name("hint-batcher".into())
                .spawn(move || batcher::run(interactive_rx, Lane::Interactive, batching, stats))?
        };
        let bulk = {
            let stats = shared.bulk.clone();
            let pool = rayon::ThreadPoolBuilder::new()
                .thread_name(|i| format!("hint-bulk-{i}"))
                .start_handler(|_| threads::lowest_priority())
                .build()
                .map_err(|e| ServerError::Config(format!("the bulk lane's threads: {e}")))?;
            std::thread::Builder::new().name("hint-bulk".into()).spawn(move || {
                threads::lowest_priority();
                pool.install(|| batcher::run(bulk_rx, Lane::Bulk, batching, stats));
            })?
        };
        let (health_reporter, health) = tonic_health::server::health_reporter();
        health_reporter.set_serving::<PlannerServer<PlannerService>>().await;
        // Both reflection versions: grpcurl speaks v1, grpcio-reflection, grpcui and older
        // grpcurl v1alpha.
        let reflection = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(hint_proto::FILE_DESCRIPTOR_SET)
            .build_v1()?;
        let reflection_alpha = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(hint_proto::FILE_DESCRIPTOR_SET)
            .build_v1alpha()?;
        let planner = PlannerService::server(shared.clone());
        let metrics_task = listeners.metrics.map(|l| {
            let app = axum::Router::new()
                .route("/metrics", axum::routing::get(|| async { metrics::handle().render() }));
            tokio::spawn(async move { axum::serve(l, app).await })
        });
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            shutdown.await;
            let _ = stop_tx.send(true);
        });
        let health_task = listeners.health.map(|l| {
            let health = health.clone();
            let mut stop = stop_rx.clone();
            tokio::spawn(async move {
                tonic::transport::Server::builder()
                    .add_service(health)
                    .serve_with_incoming_shutdown(TcpIncoming::from(l), async move {
                        let _ = stop.wait_for(|s| *s).await;
                    })
                    .await
            })
        });
        let mut builder = tonic::transport::Server::builder()
            .max_concurrent_streams(c.max_concurrent_streams)
            .http2_keepalive_interval(Some(c.keepalive_interval))
            .http2_keepalive_timeout(Some(c.keepalive_timeout));
        match &self.tls {
            Some(tls) => builder = builder.tls_config(tls.clone())?,
            None => tracing::warn!(
                "serving plaintext: anyone on the network can read and forge plans; give \
                 --tls-cert and --tls-key"
            ),
        }
        if shared.credentials.load().is_empty() {
            tracing::warn!(
                "no credentials file (--tokens): anyone who reaches the port may plan; Reload \
                 over gRPC is refused (SIGHUP reloads)"
            );
        }
        let connections = shared.connections.clone();
        let incoming = Incoming::new(listeners.grpc, connections.clone(), c.connections);
        let drain_started = Arc::new(std::sync::OnceLock::<Instant>::new());
        let serve = {
            let mut stop = stop_rx.clone();
            let (connections, shared, started) =
                (connections.clone(), shared.clone(), drain_started.clone());
            builder
                .layer(TrackStreamsLayer::new(connections.clone()))
                .add_service(health)
                .add_service(reflection)
                .add_service(reflection_alpha)
                .add_service(planner)
                .serve_with_incoming_shutdown(incoming, async move {
                    let _ = stop.wait_for(|s| *s).await;
                    let _ = started.set(Instant::now());
                    health_reporter.set_not_serving::<PlannerServer<PlannerService>>().await;
                    let _ = shared.draining.send(true);
                    connections.drain();
                    tracing::info!(
                        connections = connections.len(),
                        streams = connections.streams(),
                        "shutting down: no new connections; open streams end after their \
                         current message; finishing admitted requests"
                    );
                })
        };
        let drain_timeout = c.drain_timeout;
        let deadline = {
            let mut stop = stop_rx.clone();
            async move {
                let _ = stop.wait_for(|s| *s).await;
                tokio::time::sleep(drain_timeout).await;
            }
        };
        tokio::pin!(serve);
        let result = tokio::select! {
            r = &mut serve => r,
            _ = deadline => {
                tracing::warn!(
                    connections = connections.len(),
                    streams = connections.streams(),
                    drain_timeout_s = drain_timeout.as_secs_f64(),
                    "the drain deadline passed: cutting what is still open"
                );
                connections.cut();
                // The cut connections end at their next read or write.
                match tokio::time::timeout(Duration::from_secs(1), &mut serve).await {
                    Ok(r) => r,
                    Err(_) => {
                        tracing::warn!("connections still open after the cut; returning anyway");
                        Ok(())
                    }
                }
            }
        };
        // Every handler has returned: close the queues; the batchers answer what is left and end.
        if let Ok(mut q) = shared.queues.lock() {
            q.interactive.take();
            q.bulk.take();
        }
        for batcher in [interactive, bulk] {
            let _ = tokio::task::spawn_blocking(move || batcher.join()).await;
        }
        // Every plan is answered: the capture writer joins what it has and writes its shards.
        if let Some(c) = shared.capture.clone() {
            let _ = tokio::task::spawn_blocking(move || c.shutdown(Duration::from_secs(30))).await;
        }
        if let Some(s) = shared.shadow.clone() {
            let _ = tokio::task::spawn_blocking(move || s.shutdown()).await;
        }
        if let Some(t) = metrics_task {
            t.abort();
        }
        if let Some(t) = health_task {
            let _ = t.await;
        }
        if let Some(t) = drain_started.get() {
            tracing::info!(drained_s = t.elapsed().as_secs_f64(), "stopped");
        }
        result?;
        Ok(())
    }
}
