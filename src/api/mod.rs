//! The network front ends of the service: REST ([`rest`], axum) and gRPC ([`grpc`],
//! tonic, with `grpc.health.v1` and reflection), started and drained together.
//!
//! Drain (SIGTERM or SIGINT): readiness turns 503, every EMG stream gets a final
//! zero-stimulation update and ends, both servers stop accepting and finish in-flight
//! requests, every session's stimulation is stopped and its state saved, the telemetry
//! queue is flushed and the database checkpointed, all within [`DRAIN_DEADLINE`].

pub mod error;
pub mod grpc;
pub mod http;
pub mod rest;

use crate::service::{Service, ServiceOptions};
use crate::store::Store;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// Everything is done within this after a drain starts (the issue allows 5 s).
pub const DRAIN_DEADLINE: Duration = Duration::from_secs(4);

#[derive(Debug, Clone)]
pub struct ServeConfig {
    pub db: PathBuf,
    pub http: SocketAddr,
    pub grpc: SocketAddr,
    pub options: ServiceOptions,
}

/// A running server.
pub struct Running {
    pub http_addr: SocketAddr,
    pub grpc_addr: SocketAddr,
    pub service: Arc<Service>,
    http_task: tokio::task::JoinHandle<()>,
    grpc_task: tokio::task::JoinHandle<()>,
    stop: tokio::sync::watch::Sender<bool>,
}

/// gRPC keepalive (issue 21): the server pings every connection each 2 s and closes one
/// whose answer is 3 s late, so a device that vanished without a FIN (power, radio)
/// frees its session's stream within about 5 s for a replacement
/// (`security::a_vanished_grpc_client_frees_its_session_for_a_new_stream`).
const GRPC_KEEPALIVE_INTERVAL: std::time::Duration = std::time::Duration::from_secs(2);
const GRPC_KEEPALIVE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(3);
/// HTTP/2 streams at once on one connection: a device needs one, a dashboard a few.
pub(crate) const GRPC_MAX_CONCURRENT_STREAMS: u32 = 32;
/// Bytes a stream (a connection) may have in flight toward the server: about 1 s of the
/// largest default stream (8 channels × 2 kHz of f32 is 64 kB/s). hyper's default, 1 MiB
/// each, let an overloaded server buffer 15 s of every device's EMG unseen (at 300
/// sessions, 0.9 MB per session and 16 s of backlog while the server-side latency, taken
/// from a frame's decoding on, looked fine); a full window holds the device back instead,
/// which it sees and the load test counts.
const GRPC_STREAM_WINDOW_BYTES: u32 = 64 * 1024;
/// A connection's window is every stream's: behind a gateway (Envoy multiplexes its
/// streams to a replica over few connections) one lagging stream's backlog must not hold
/// back the others on its connection.
const GRPC_CONNECTION_WINDOW_BYTES: u32 = GRPC_MAX_CONCURRENT_STREAMS * GRPC_STREAM_WINDOW_BYTES;

/// Open the store, start the service and bind both servers.
pub async fn start(cfg: ServeConfig) -> Result<Running, String> {
    let store = Store::open(&cfg.db)
        .await
        .map_err(|e| format!("opening {}: {e}", cfg.db.display()))?;
    let service = Service::start(store, cfg.options.clone())
        .await
        .map_err(|e| format!("starting the service: {e}"))?;
    let (stop, stop_rx) = tokio::sync::watch::channel(false);

    let http = tokio::net::TcpListener::bind(cfg.http)
        .await
        .map_err(|e| format!("binding HTTP {}: {e}", cfg.http))?;
    let http_addr = http.local_addr().map_err(|e| e.to_string())?;
    let app = rest::app(service.clone());
    let http_task = tokio::spawn(http::serve(http, app, stop_rx.clone()));

    let grpc = tokio::net::TcpListener::bind(cfg.grpc)
        .await
        .map_err(|e| format!("binding gRPC {}: {e}", cfg.grpc))?;
    let grpc_addr = grpc.local_addr().map_err(|e| e.to_string())?;
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<grpc::pb::fes_arm_server::FesArmServer<grpc::GrpcApi>>()
        .await;
    // Both reflection versions: grpcurl speaks v1, Python's grpcio-reflection v1alpha.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(grpc::pb::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection()
        .build_v1()
        .map_err(|e| format!("gRPC reflection: {e}"))?;
    let reflection_v1alpha = reflection()
        .build_v1alpha()
        .map_err(|e| format!("gRPC reflection: {e}"))?;
    let api = grpc::pb::fes_arm_server::FesArmServer::new(grpc::GrpcApi {
        service: service.clone(),
    })
    .max_decoding_message_size(grpc::MESSAGE_LIMIT_BYTES)
    .max_encoding_message_size(grpc::MESSAGE_LIMIT_BYTES);
    let mut rx = stop_rx.clone();
    let incoming = tokio_stream::wrappers::TcpListenerStream::new(grpc);
    let grpc_task = tokio::spawn(async move {
        let r = tonic::transport::Server::builder()
            .tcp_nodelay(true)
            .http2_keepalive_interval(Some(GRPC_KEEPALIVE_INTERVAL))
            .http2_keepalive_timeout(Some(GRPC_KEEPALIVE_TIMEOUT))
            .max_concurrent_streams(GRPC_MAX_CONCURRENT_STREAMS)
            .initial_stream_window_size(GRPC_STREAM_WINDOW_BYTES)
            .initial_connection_window_size(GRPC_CONNECTION_WINDOW_BYTES)
            .add_service(health_service)
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha)
            .add_service(api)
            .serve_with_incoming_shutdown(incoming, async move {
                let _ = rx.wait_for(|v| *v).await;
                health_reporter
                    .set_not_serving::<grpc::pb::fes_arm_server::FesArmServer<grpc::GrpcApi>>()
                    .await;
            })
            .await;
        if let Err(e) = r {
            tracing::error!(error = %e, "gRPC server failed");
        }
    });
    tracing::info!(%http_addr, %grpc_addr, db = %cfg.db.display(), "fesarm serving");
    Ok(Running {
        http_addr,
        grpc_addr,
        service,
        http_task,
        grpc_task,
        stop,
    })
}

impl Running {
    /// Drain and stop (see the module docs).
    pub async fn shutdown(self) {
        let t0 = std::time::Instant::now();
        tracing::info!("draining");
        self.service.begin_drain();
        self.service.cancel_all_work("server stopping").await;
        // Let the streams send their final updates before the servers stop.
        tokio::time::sleep(Duration::from_millis(100)).await;
        let _ = self.stop.send(true);
        let left = DRAIN_DEADLINE.saturating_sub(t0.elapsed());
        let servers = async {
            let _ = self.http_task.await;
            let _ = self.grpc_task.await;
        };
        if tokio::time::timeout(left.saturating_sub(Duration::from_secs(1)), servers)
            .await
            .is_err()
        {
            tracing::warn!("servers did not finish in time; stopping anyway");
        }
        let left = DRAIN_DEADLINE.saturating_sub(t0.elapsed());
        let _ = tokio::time::timeout(left, async {
            self.service.shutdown_sessions().await;
            self.service.close_store().await;
        })
        .await;
        tracing::info!(elapsed_ms = t0.elapsed().as_millis() as u64, "stopped");
    }
}

/// Serve until SIGTERM or SIGINT, then drain.
pub async fn serve(cfg: ServeConfig) -> Result<(), String> {
    let running = start(cfg).await?;
    wait_for_signal().await;
    running.shutdown().await;
    Ok(())
}

async fn wait_for_signal() {
    use tokio::signal::unix::{SignalKind, signal};
    match (
        signal(SignalKind::terminate()),
        signal(SignalKind::interrupt()),
    ) {
        (Ok(mut term), Ok(mut int)) => {
            tokio::select! {
                _ = term.recv() => tracing::info!("SIGTERM"),
                _ = int.recv() => tracing::info!("SIGINT"),
            }
        }
        _ => {
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}
