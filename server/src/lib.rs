//! `ecovla serve`: the configured policy behind openpi's websocket protocol
//! (`Physical-Intelligence/openpi: src/openpi/serving/websocket_policy_server.py`, spoken by
//! `packages/openpi-client`), so openpi's example clients and simulators drive ecovla
//! unchanged.
//!
//! - Any path upgrades to a websocket; `GET /healthz` answers `200 OK\n`.
//! - Per connection: its own policy (EAP state and CogACT's ensemble start fresh with each
//!   client and never leak between clients), the metadata frame first, then request →
//!   response ([`session`]). Inference runs on blocking threads, at most
//!   `[serve] concurrent_inferences` at once (default 1: queued on one device); every
//!   socket keeps answering meanwhile.
//! - A bad request gets openpi's error behaviour for that client only: a text frame with
//!   the message and close 1011.
//! - The request keys: [`mapping`]; the wire format: [`wire`].
//! - Each client's per-step reports and actions are written as `ecovla run --json` writes
//!   them, when a path is given.

pub mod mapping;
mod session;
pub mod wire;

use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::ws::WebSocketUpgrade;
use axum::extract::{ConnectInfo, State};
use axum::response::Response;
use axum::routing::get;
use axum::Router;
use ecovla_core::config::ServeConfig;
use ecovla_core::model::{ModelSummary, Policy};
use ecovla_core::report::StepReport;
use tokio::net::TcpListener;
use tokio::sync::{watch, Semaphore};

/// Builds one client's policy (on a blocking thread).
pub type PolicyFactory = Arc<dyn Fn() -> Result<Box<dyn Policy>, String> + Send + Sync>;

/// What the server needs to know besides the policy.
#[derive(Debug, Clone)]
pub struct ServerSettings {
    pub serve: ServeConfig,
    /// Per-client run records: `PATH` becomes `STEM.client{N}.EXT`.
    pub json: Option<PathBuf>,
    pub adapter: String,
    pub method: String,
    pub orchestration: String,
    pub threads: usize,
    /// Where the policies run (`Device::describe`).
    pub device: String,
    /// The resolved config, recorded in each client's run record.
    pub config: Option<serde_json::Value>,
}

/// Counters over every client, for the progress line.
#[derive(Debug, Default)]
struct Stats {
    steps: u64,
    triggers: u64,
    connected: usize,
    clients: usize,
    /// The latest step latencies (ms), at most [`LATENCY_WINDOW`].
    latencies: std::collections::VecDeque<f64>,
    /// The per-client record files written.
    written: Vec<PathBuf>,
}

const LATENCY_WINDOW: usize = 1000;

/// State shared by every connection.
pub(crate) struct Shared {
    settings: ServerSettings,
    factory: PolicyFactory,
    queue: Arc<Semaphore>,
    shutdown: watch::Receiver<bool>,
    next_client: AtomicUsize,
    stats: Mutex<Stats>,
}

impl Shared {
    fn log(&self, line: &str) {
        eprintln!("serve: {line}");
    }

    fn record_step(&self, r: &StepReport) {
        let mut s = self.stats.lock().expect("stats lock");
        s.steps += 1;
        s.triggers += u64::from(r.triggered);
        if s.latencies.len() == LATENCY_WINDOW {
            s.latencies.pop_front();
        }
        s.latencies.push_back(r.latency_ms.total);
    }

    fn finish_client(
        &self,
        id: usize,
        peer: SocketAddr,
        model: ModelSummary,
        steps: Vec<StepReport>,
        actions: Vec<Vec<f32>>,
    ) {
        if let Some(path) = &self.settings.json {
            let path = client_path(path, id);
            let record = session::record(self, id, peer, model, steps, actions);
            let text = serde_json::to_string_pretty(&record).expect("records serialize") + "\n";
            match ecovla_checkpoint::write_file_atomically(&path, text.as_bytes()) {
                Ok(()) => {
                    self.log(&format!("client {id}: run record {}", path.display()));
                    self.stats.lock().expect("stats lock").written.push(path);
                }
                Err(e) => self.log(&format!("client {id}: cannot write its record: {e}")),
            }
        }
        self.stats.lock().expect("stats lock").connected -= 1;
    }

    /// `served N steps to M clients (K connected), trigger rate, median latency`.
    fn progress(&self) -> String {
        let s = self.stats.lock().expect("stats lock");
        let mut lat: Vec<f64> = s.latencies.iter().copied().collect();
        lat.sort_by(f64::total_cmp);
        let median = lat
            .get(lat.len() / 2)
            .map_or("-".into(), |m| format!("{m:.1} ms"));
        let rate = if s.steps == 0 {
            0.0
        } else {
            100.0 * s.triggers as f64 / s.steps as f64
        };
        format!(
            "{} steps served to {} clients ({} connected), trigger rate {rate:.1}%, latency median {median}",
            s.steps, s.clients, s.connected
        )
    }
}

/// `PATH` with `.client{id}` before its extension.
pub fn client_path(path: &Path, id: usize) -> PathBuf {
    let stem = path
        .file_stem()
        .map_or("serve".into(), |s| s.to_string_lossy().into_owned());
    let name = match path.extension() {
        Some(ext) => format!("{stem}.client{id}.{}", ext.to_string_lossy()),
        None => format!("{stem}.client{id}"),
    };
    path.with_file_name(name)
}

async fn upgrade(
    ws: WebSocketUpgrade,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    State(shared): State<Arc<Shared>>,
) -> Response {
    let limit = shared.settings.serve.max_message_mib << 20;
    let id = shared.next_client.fetch_add(1, Ordering::SeqCst) + 1;
    {
        let mut s = shared.stats.lock().expect("stats lock");
        s.connected += 1;
        s.clients += 1;
    }
    ws.max_message_size(limit)
        .max_frame_size(limit)
        .on_failed_upgrade({
            let shared = shared.clone();
            move |e| {
                shared.log(&format!("client {id} ({peer}): upgrade failed: {e}"));
                shared.stats.lock().expect("stats lock").connected -= 1;
            }
        })
        .on_upgrade(move |socket| session::run(socket, shared, id, peer))
}

/// Serves on `listener` until `shutdown` resolves, then closes every connection (code
/// 1001), writes the records of the clients still connected, and returns the record files
/// written.
pub async fn serve(
    listener: TcpListener,
    settings: ServerSettings,
    factory: PolicyFactory,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<Vec<PathBuf>> {
    let (tx, rx) = watch::channel(false);
    let shared = Arc::new(Shared {
        queue: Arc::new(Semaphore::new(settings.serve.concurrent_inferences)),
        settings,
        factory,
        shutdown: rx.clone(),
        next_client: AtomicUsize::new(0),
        stats: Mutex::new(Stats::default()),
    });
    let app = Router::new()
        .route("/healthz", get(|| async { "OK\n" }))
        .fallback(upgrade)
        .with_state(shared.clone());
    // The progress line, every 10 s while something changes.
    let progress = {
        let shared = shared.clone();
        tokio::spawn(async move {
            let mut last = String::new();
            loop {
                tokio::time::sleep(Duration::from_secs(10)).await;
                let line = shared.progress();
                if line != last {
                    shared.log(&line);
                    last = line;
                }
            }
        })
    };
    let mut stop = rx.clone();
    tokio::spawn(async move {
        shutdown.await;
        let _ = tx.send(true);
    });
    let server = axum::serve(
        listener,
        app.into_make_service_with_connect_info::<SocketAddr>(),
    )
    .with_graceful_shutdown(async move {
        let _ = stop.wait_for(|s| *s).await;
    });
    let result = server.await;
    // Sessions end on the signal; give them time to close and write their records.
    for _ in 0..100 {
        if shared.stats.lock().expect("stats lock").connected == 0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    progress.abort();
    shared.log(&shared.progress());
    result?;
    let written = std::mem::take(&mut shared.stats.lock().expect("stats lock").written);
    Ok(written)
}

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_records_get_their_own_file() {
        assert_eq!(
            client_path(Path::new("out/serve.json"), 3),
            Path::new("out/serve.client3.json")
        );
        assert_eq!(client_path(Path::new("log"), 1), Path::new("log.client1"));
    }
}
