//! `ecovla serve`: the configured policy behind openpi's websocket protocol
//! (`ecovla-server`), one policy per client.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::Args;
use ecovla_core::config::Config;
use ecovla_server::{PolicyFactory, ServerSettings};

use crate::policy_loader::build_policy;
use crate::run::orchestration_name;

#[derive(Args, Debug)]
pub struct ServeArgs {
    /// The config file (TOML); its `[serve]` table maps the request keys (default: the
    /// `libero` preset of openpi's LIBERO client)
    #[arg(long)]
    pub config: PathBuf,
    /// The address to listen on
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// The port (openpi's default 8000; 0 picks a free one, printed at start)
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Write each client's per-step reports, actions and summary as `ecovla run --json`
    /// does: PATH becomes STEM.client{N}.EXT, written when the client disconnects
    #[arg(long)]
    pub json: Option<PathBuf>,
}

pub fn run(args: &ServeArgs) -> anyhow::Result<()> {
    let config = Config::load(&args.config)?;
    // The first policy is built here: a config that cannot build fails before listening.
    let first = build_policy(config.clone())?;
    let summary = first.policy.summary();
    let origin = config
        .model
        .path
        .as_ref()
        .map_or("built-in demo".into(), |p| p.display().to_string());
    let settings = ServerSettings {
        serve: config.serve.clone().unwrap_or_default(),
        json: args.json.clone(),
        adapter: config.model.adapter.clone(),
        method: config.pruning.method.name().into(),
        orchestration: orchestration_name(&config).into(),
        threads: first.device.threads(),
        device: first.device.describe(),
        config: Some(serde_json::to_value(&config)?),
    };
    let spare = std::sync::Mutex::new(Some(first.policy));
    let factory: PolicyFactory = Arc::new(move || {
        if let Some(p) = spare.lock().expect("spare policy lock").take() {
            return Ok(p);
        }
        build_policy(config.clone())
            .map(|l| l.policy)
            .map_err(|e| format!("{e:#}"))
    });
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async {
        let addr: SocketAddr = format!("{}:{}", args.host, args.port)
            .parse()
            .with_context(|| format!("`{}:{}` is not a socket address", args.host, args.port))?;
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .with_context(|| format!("listening on {addr}"))?;
        let local = listener.local_addr()?;
        println!(
            "ecovla serve: {} ({}), method {}, {} threads, preset {} — listening on ws://{local} (GET /healthz)",
            summary.adapter,
            origin,
            settings.method,
            settings.threads,
            settings.serve.preset.name()
        );
        let written =
            ecovla_server::serve(listener, settings, factory, ecovla_server::shutdown_signal())
                .await?;
        for p in written {
            println!("run record: {}", p.display());
        }
        Ok(())
    })
}
