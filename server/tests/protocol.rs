//! The openpi protocol end to end over loopback, with a real policy (the OpenVLA-OFT demo)
//! and a plain websocket client: metadata first, request → response, `/healthz`, and a bad
//! request closing with 1011 while another client keeps being served. (The suite under
//! `tests/serve/` drives the same server with openpi's own Python client.)

use std::sync::Arc;

use ecovla_core::config::{Config, ServeConfig};
use ecovla_server::wire::{self, NdArray};
use ecovla_server::{PolicyFactory, ServerSettings};
use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use tokio_tungstenite::tungstenite::Message;

fn demo() -> Config {
    Config::parse(
        "[model]\nadapter = \"openvla-oft\"\n[pruning]\nmethod = \"eap\"\n",
        std::path::Path::new("/t.toml"),
    )
    .unwrap()
}

fn u8_image(side: usize, fill: u8) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (
            Value::Binary(b"data".to_vec()),
            Value::Binary(vec![fill; side * side * 3]),
        ),
        (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(vec![Value::from(side), Value::from(side), Value::from(3)]),
        ),
    ])
}

fn libero_request(fill: u8) -> Vec<u8> {
    wire::encode(&Value::Map(vec![
        (Value::from("observation/image"), u8_image(224, fill)),
        (
            Value::from("observation/wrist_image"),
            u8_image(200, fill / 2),
        ),
        (
            Value::from("observation/state"),
            NdArray::encode_f32(&[0.1; 8], &[8]),
        ),
        (
            Value::from("prompt"),
            Value::from("put the red block in the bowl"),
        ),
    ]))
}

fn get<'a>(v: &'a Value, key: &str) -> &'a Value {
    wire::lookup(v, key).unwrap_or_else(|| panic!("no `{key}` in {v}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metadata_requests_errors_and_healthz() {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let config = demo();
    let factory: PolicyFactory = Arc::new(move || {
        ecovla_openvla_oft::build_policy(&config, ecovla_kernels::Device::cpu(Some(1)))
            .map_err(|e| e.to_string())
    });
    let settings = ServerSettings {
        serve: ServeConfig::default(),
        json: None,
        adapter: "openvla-oft".into(),
        method: "eap".into(),
        orchestration: "interleaved".into(),
        threads: 1,
        device: "cpu (test, 1 thread)".into(),
        config: None,
    };
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(ecovla_server::serve(listener, settings, factory, async {
        let _ = stop_rx.await;
    }));

    // GET /healthz over plain HTTP/1.1.
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut http = tokio::net::TcpStream::connect(addr).await.unwrap();
    http.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut reply = String::new();
    http.read_to_string(&mut reply).await.unwrap();
    assert!(
        reply.starts_with("HTTP/1.1 200") && reply.ends_with("OK\n"),
        "{reply}"
    );

    let url = format!("ws://{addr}/any/path");
    let (mut good, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
    let meta = match good.next().await.unwrap().unwrap() {
        Message::Binary(b) => wire::decode(&b).unwrap(),
        other => panic!("metadata must be binary, got {other:?}"),
    };
    assert_eq!(get(&meta, "adapter").as_str(), Some("openvla-oft"));
    assert_eq!(get(&meta, "action_horizon").as_u64(), Some(8));

    let mut prev_total = false;
    for fill in [40u8, 41] {
        good.send(Message::Binary(libero_request(fill).into()))
            .await
            .unwrap();
        let resp = match good.next().await.unwrap().unwrap() {
            Message::Binary(b) => wire::decode(&b).unwrap(),
            other => panic!("{other:?}"),
        };
        let a = wire::as_array(get(&resp, "actions"), "actions").unwrap();
        assert_eq!(a.shape, [8, 7]);
        assert!(get(&resp, "policy_timing.infer_ms").as_f64().unwrap() > 0.0);
        assert_eq!(
            wire::lookup(&resp, "server_timing.prev_total_ms").is_some(),
            prev_total
        );
        prev_total = true;
    }

    // A bad request: a text frame with the message, then close 1011 — for that client only.
    let (mut bad, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
    bad.next().await.unwrap().unwrap();
    bad.send(Message::Binary(wire::encode(&Value::Map(vec![])).into()))
        .await
        .unwrap();
    match bad.next().await.unwrap().unwrap() {
        Message::Text(t) => assert!(t.contains("missing key `observation/image`"), "{t}"),
        other => panic!("{other:?}"),
    }
    match bad.next().await.unwrap().unwrap() {
        Message::Close(Some(f)) => assert_eq!(u16::from(f.code), 1011),
        other => panic!("{other:?}"),
    }
    good.send(Message::Binary(libero_request(42).into()))
        .await
        .unwrap();
    assert!(matches!(
        good.next().await.unwrap().unwrap(),
        Message::Binary(_)
    ));

    // Shutdown closes the live connection with 1001 ("going away").
    stop_tx.send(()).unwrap();
    match good.next().await {
        Some(Ok(Message::Close(Some(f)))) => assert_eq!(u16::from(f.code), 1001),
        other => panic!("{other:?}"),
    }
    server.await.unwrap().unwrap();
}
