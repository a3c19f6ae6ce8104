//! `ecovla models`: the adapters this build can run, and where each comes from.

use std::path::PathBuf;

use ecovla_core::config::Config;
use ecovla_core::registry::AdapterRegistry;
use serde::Serialize;

use crate::policy_loader::adapters;

#[derive(clap::Args, Debug)]
pub struct ModelsArgs {
    /// Also list the plugin named in this config's `[plugin] path`.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Also write the list as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Serialize)]
struct ModelEntry<'a> {
    name: &'a str,
    origin: String,
    /// The plugin's file (absent for a static adapter).
    plugin_path: Option<String>,
    description: &'a str,
    config_defaults: &'a str,
    loads: &'a [String],
}

/// Lists the static adapters and the plugins of `--plugin` and of the config's
/// `[plugin] path`, with where each came from.
pub fn run(args: &ModelsArgs) -> anyhow::Result<()> {
    let config_plugin = match &args.config {
        Some(path) => Config::load(path)?.plugin.map(|p| p.path),
        None => None,
    };
    let adapters = adapters(config_plugin.as_deref())?;
    let registry = &adapters.registry;
    print!("{}", render_table(registry));
    if registry.iter().any(|a| {
        matches!(
            a.origin,
            ecovla_core::registry::AdapterOrigin::Plugin { .. }
        )
    }) {
        println!("{PLUGIN_NOTE}");
    }
    if let Some(path) = &args.json {
        let entries: Vec<_> = registry
            .entries()
            .map(|e| {
                let a = &e.descriptor;
                ModelEntry {
                    name: &a.name,
                    origin: match &a.origin {
                        ecovla_core::registry::AdapterOrigin::Static => "static".into(),
                        ecovla_core::registry::AdapterOrigin::Plugin { .. } => "plugin".into(),
                    },
                    plugin_path: match &a.origin {
                        ecovla_core::registry::AdapterOrigin::Static => None,
                        ecovla_core::registry::AdapterOrigin::Plugin { path } => {
                            Some(path.display().to_string())
                        }
                    },
                    description: &a.description,
                    config_defaults: &e.info.config_defaults,
                    loads: &e.info.loads,
                }
            })
            .collect();
        crate::run::write_json(path, &serde_json::json!({ "adapters": entries }))?;
    }
    Ok(())
}

/// Said wherever plugins are listed: what loading one means.
pub const PLUGIN_NOTE: &str = "note: a plugin is native code: loading it runs it with your \
user's rights, like any program you start. Load only libraries you trust; each is opened \
exactly at the path given, never searched for.";

fn render_table(registry: &AdapterRegistry) -> String {
    if registry.is_empty() {
        return "no adapters registered in this build\n".to_string();
    }
    let width = registry
        .iter()
        .map(|a| a.name.len())
        .max()
        .unwrap_or(0)
        .max(4);
    let owidth = registry
        .iter()
        .map(|a| a.origin.to_string().len())
        .max()
        .unwrap_or(0)
        .max(8);
    let mut out = format!("{:width$}  {:owidth$}  description\n", "name", "origin");
    for a in registry.iter() {
        out += &format!(
            "{:width$}  {:owidth$}  {}\n",
            a.name,
            a.origin.to_string(),
            a.description
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use crate::policy_loader::static_registry;

    #[test]
    fn static_adapters_publish_config_defaults_that_parse() {
        let registry = static_registry();
        for name in ["openvla-oft", "pi05"] {
            let entry = registry.entry(name).unwrap();
            assert!(!entry.info.loads.is_empty(), "{name}");
            let cfg = ecovla_core::config::Config::parse(
                &entry.info.config_defaults,
                std::path::Path::new(name),
            )
            .unwrap();
            assert_eq!(cfg.model.adapter, name);
        }
    }

    use super::*;
    use ecovla_core::registry::{AdapterDescriptor, AdapterOrigin};

    #[test]
    fn table_lists_name_origin_and_description() {
        let mut r = AdapterRegistry::new();
        assert_eq!(render_table(&r), "no adapters registered in this build\n");
        r.register(AdapterDescriptor {
            name: "openvla-oft".into(),
            description: "OpenVLA-OFT".into(),
            origin: AdapterOrigin::Static,
            build: None,
        })
        .unwrap();
        assert_eq!(
            render_table(&r),
            "name         origin    description\nopenvla-oft  static    OpenVLA-OFT\n"
        );
        r.register(AdapterDescriptor {
            name: "mine".into(),
            description: "My VLA".into(),
            origin: AdapterOrigin::Plugin {
                path: "/opt/libmine.so".into(),
            },
            build: None,
        })
        .unwrap();
        assert_eq!(
            render_table(&r),
            "name         origin                  description\n\
             openvla-oft  static                  OpenVLA-OFT\n\
             mine         plugin /opt/libmine.so  My VLA\n"
        );
    }
}
