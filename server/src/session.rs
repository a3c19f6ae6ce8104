//! One client connection: openpi's protocol on the socket, the policy off it.
//!
//! ```text
//! connect   build this client's policy (its own EAP history, pattern, ensemble)
//!           → binary frame: msgpack metadata
//! loop      binary frame: msgpack-numpy observation
//!           → queue for the device (serve.concurrent_inferences at once) → policy.step
//!           → binary frame: {actions [H, A] f4, policy_timing, server_timing, ecovla}
//! error     text frame with the message, close 1011 (openpi's behaviour); others unaffected
//! ```
//!
//! While the policy is built or an inference runs (on a blocking thread), the socket task
//! keeps reading, so pings are answered (the openpi client pings every 20 s and gives up
//! after 20 s more) and a disconnect is noticed. A request that arrives during an inference
//! waits its turn.

use std::collections::VecDeque;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::ws::{CloseFrame, Message, WebSocket};
use ecovla_core::model::{Policy, StepOutput};
use ecovla_core::record::RunRecord;
use ecovla_core::report::{RunSummary, StepReport};
use rmpv::Value;
use tokio::sync::watch;

use crate::mapping::{Cameras, KeyMap};
use crate::wire::{self, NdArray};
use crate::Shared;

/// openpi's close reason after an error frame.
const INTERNAL_ERROR_REASON: &str = "Internal server error. Traceback included in previous frame.";

/// What happened while waiting on a job with the socket polled.
enum Polled<T> {
    Done(T),
    Disconnected,
    Shutdown,
}

/// Awaits `job` while reading the socket: control frames are answered by the socket
/// itself, data frames (and read errors such as an oversized frame) are queued in
/// `pending`, a close or a dropped connection ends the wait.
async fn poll_while<T>(
    socket: &mut WebSocket,
    shutdown: &mut watch::Receiver<bool>,
    pending: &mut VecDeque<Result<Message, String>>,
    job: impl Future<Output = T>,
) -> Polled<T> {
    tokio::pin!(job);
    if *shutdown.borrow() {
        return Polled::Shutdown;
    }
    loop {
        tokio::select! {
            out = &mut job => return Polled::Done(out),
            msg = socket.recv() => match msg {
                None | Some(Ok(Message::Close(_))) => return Polled::Disconnected,
                Some(Ok(Message::Ping(_) | Message::Pong(_))) => {}
                Some(Ok(m)) => pending.push_back(Ok(m)),
                Some(Err(e)) => {
                    pending.push_back(Err(e.to_string()));
                    // A read error leaves the connection unusable: stop reading it.
                    return Polled::Done((&mut job).await);
                }
            },
            _ = shutdown.changed() => return Polled::Shutdown,
        }
    }
}

/// Whether a read error is the peer going away (a reset or a close without handshake)
/// rather than a bad frame. axum boxes tungstenite's error, so its text is what is left.
fn is_disconnect(error: &str) -> bool {
    [
        "without closing handshake",
        "Connection reset",
        "closed",
        "Broken pipe",
    ]
    .iter()
    .any(|s| error.contains(s))
}

/// openpi's error behaviour: the message as a text frame, then close 1011.
async fn send_error(socket: &mut WebSocket, message: &str) {
    let _ = socket.send(Message::Text(message.to_string().into())).await;
    let _ = socket
        .send(Message::Close(Some(CloseFrame {
            code: 1011,
            reason: INTERNAL_ERROR_REASON.into(),
        })))
        .await;
}

/// The metadata frame: what the client may ask and what it gets back.
fn metadata(shared: &Shared, policy: &dyn Policy, keys: &KeyMap) -> Value {
    let s = policy.summary();
    let ensemble = s.dim("ensemble_horizon").unwrap_or(0) > 0;
    let mut m = vec![
        (Value::from("adapter"), Value::from(s.adapter.as_str())),
        (
            Value::from("ecovla_version"),
            Value::from(env!("CARGO_PKG_VERSION")),
        ),
        (Value::from("model"), Value::from(s.description.as_str())),
        (Value::from("observation_keys"), keys.to_value()),
        (
            Value::from("cameras"),
            Value::from(keys.images.len() as u64),
        ),
        (
            Value::from("pruning"),
            Value::from(shared.settings.method.as_str()),
        ),
    ];
    // What one response's `actions` holds: the chunk, or the one ensembled action.
    if let Some(h) = s.dim("chunk") {
        let h = if ensemble { 1 } else { h };
        m.push((Value::from("action_horizon"), Value::from(h as u64)));
    }
    if let Some(a) = s.dim("action_dim") {
        m.push((Value::from("action_dim"), Value::from(a as u64)));
    }
    Value::Map(m)
}

fn timing(pairs: &[(&str, f64)]) -> Value {
    Value::Map(
        pairs
            .iter()
            .map(|(k, v)| (Value::from(*k), Value::F64(*v)))
            .collect(),
    )
}

/// The response to one request.
fn response(out: &StepOutput, policy_ms: f64, server_ms: f64, prev_total_ms: Option<f64>) -> Value {
    let a = &out.actions;
    let mut server = vec![("infer_ms", server_ms)];
    if let Some(p) = prev_total_ms {
        server.push(("prev_total_ms", p));
    }
    let r = &out.report;
    Value::Map(vec![
        (
            Value::from("actions"),
            NdArray::encode_f32(&a.actions, &[a.horizon, a.dim]),
        ),
        (
            Value::from("policy_timing"),
            timing(&[("infer_ms", policy_ms)]),
        ),
        (Value::from("server_timing"), timing(&server)),
        (
            Value::from("ecovla"),
            Value::Map(vec![
                (Value::from("step"), Value::from(r.step)),
                (Value::from("triggered"), Value::Boolean(r.triggered)),
                (Value::from("kept_fraction"), Value::F64(r.kept_fraction)),
                (Value::from("flops"), Value::from(r.flops)),
            ]),
        ),
    ])
}

/// This client's run so far, as `ecovla run` writes it.
struct ClientRun {
    reports: Vec<StepReport>,
    actions: Vec<Vec<f32>>,
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Serves one connection to its end.
pub(crate) async fn run(mut socket: WebSocket, shared: Arc<Shared>, id: usize, peer: SocketAddr) {
    let mut shutdown = shared.shutdown.clone();
    let mut pending = VecDeque::new();
    let factory = shared.factory.clone();
    let built = poll_while(
        &mut socket,
        &mut shutdown,
        &mut pending,
        tokio::task::spawn_blocking(move || factory()),
    )
    .await;
    let mut policy = match built {
        Polled::Done(Ok(Ok(p))) => p,
        Polled::Done(Ok(Err(e))) => {
            shared.log(&format!(
                "client {id} ({peer}): cannot build the policy: {e}"
            ));
            send_error(&mut socket, &format!("cannot build the policy: {e}")).await;
            return;
        }
        Polled::Done(Err(e)) => {
            send_error(&mut socket, &format!("building the policy failed: {e}")).await;
            return;
        }
        Polled::Disconnected | Polled::Shutdown => return,
    };
    let summary = policy.summary();
    let keys = KeyMap::new(&shared.settings.serve, Cameras::of(&summary));
    let meta = wire::encode(&metadata(&shared, policy.as_ref(), &keys));
    if socket.send(Message::Binary(meta.into())).await.is_err() {
        return;
    }
    shared.log(&format!(
        "client {id} ({peer}) connected: reads {}",
        keys.describe()
    ));
    let mut run = ClientRun {
        reports: Vec::new(),
        actions: Vec::new(),
    };
    let mut prev_total_ms = None;
    let delay = Duration::from_secs_f64(shared.settings.serve.test_inference_delay_s);
    let end = loop {
        let next = match pending.pop_front() {
            Some(m) => Some(m),
            None => tokio::select! {
                m = socket.recv() => m.map(|r| r.map_err(|e| e.to_string())),
                _ = shutdown.changed() => break "server shutting down",
            },
        };
        let frame = match next {
            None | Some(Ok(Message::Close(_))) => break "disconnected",
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            Some(Ok(Message::Binary(b))) => b,
            Some(Ok(Message::Text(_))) => {
                send_error(&mut socket, "a request is a binary msgpack frame, not text").await;
                break "sent a text frame";
            }
            Some(Err(e)) if is_disconnect(&e) => break "disconnected",
            Some(Err(e)) => {
                send_error(&mut socket, &format!("cannot read the request: {e}")).await;
                break "unreadable frame";
            }
        };
        let start = Instant::now();
        let obs = match wire::decode(&frame).and_then(|v| keys.observation(&v)) {
            Ok(o) => o,
            Err(e) => {
                send_error(&mut socket, &format!("bad request: {e}")).await;
                break "bad request";
            }
        };
        let queue = shared.queue.clone();
        let job = async move {
            let permit = queue.acquire_owned().await;
            tokio::task::spawn_blocking(move || {
                let _permit = permit;
                std::thread::sleep(delay);
                let t0 = Instant::now();
                let out = policy.step(&obs);
                (policy, out, t0.elapsed())
            })
            .await
        };
        let (returned, out, policy_time) =
            match poll_while(&mut socket, &mut shutdown, &mut pending, job).await {
                Polled::Done(Ok(r)) => r,
                Polled::Done(Err(e)) => {
                    send_error(&mut socket, &format!("inference failed: {e}")).await;
                    shared.log(&format!("client {id}: inference panicked: {e}"));
                    return;
                }
                Polled::Disconnected => {
                    shared.log(&format!("client {id}: disconnected during an inference"));
                    return;
                }
                Polled::Shutdown => return,
            };
        policy = returned;
        let out = match out {
            Ok(o) => o,
            Err(e) => {
                send_error(&mut socket, &format!("inference error: {e}")).await;
                break "inference error";
            }
        };
        let frame = wire::encode(&response(
            &out,
            ms(policy_time),
            ms(start.elapsed()),
            prev_total_ms,
        ));
        if socket.send(Message::Binary(frame.into())).await.is_err() {
            break "disconnected";
        }
        prev_total_ms = Some(ms(start.elapsed()));
        shared.record_step(&out.report);
        run.reports.push(out.report);
        run.actions.push(out.actions.actions);
    };
    shared.log(&format!(
        "client {id} ({peer}): {end} after {} steps",
        run.reports.len()
    ));
    if end == "server shutting down" {
        let _ = socket
            .send(Message::Close(Some(CloseFrame {
                code: 1001,
                reason: "server shutting down".into(),
            })))
            .await;
    }
    shared.finish_client(id, peer, summary, run.reports, run.actions);
}

/// The record of a finished client, as `ecovla run --json` writes one.
pub(crate) fn record(
    shared: &Shared,
    id: usize,
    peer: SocketAddr,
    model: ecovla_core::model::ModelSummary,
    steps: Vec<StepReport>,
    actions: Vec<Vec<f32>>,
) -> RunRecord {
    let s = &shared.settings;
    RunRecord {
        adapter: s.adapter.clone(),
        method: s.method.clone(),
        orchestration: s.orchestration.clone(),
        threads: s.threads,
        device: s.device.clone(),
        episode: format!("served: client {id} ({peer})"),
        episode_phases: Vec::new(),
        config: s.config.clone(),
        model,
        summary: RunSummary::from_steps(&steps),
        steps,
        actions,
    }
}
