//! From a config file to a running policy: registry lookup (static adapters and plugins),
//! kernel context, build.
//!
//! Plugins come from `--plugin PATH` (repeatable, any command) and from the config's
//! `[plugin] path`; each is loaded with [`PluginLibrary::load`] (ABI and ecovla versions
//! checked) and registered under the adapter name it exports, so `[model] adapter` picks a
//! plugin exactly like a static adapter. A plugin whose name is already taken is refused.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{anyhow, Context};
use ecovla_core::config::Config;
use ecovla_core::model::Policy;
use ecovla_core::registry::{AdapterEntry, AdapterOrigin, AdapterRegistry};
use ecovla_kernels::Device;
use ecovla_plugin::PluginLibrary;

/// The adapters compiled into this binary.
pub fn static_registry() -> AdapterRegistry {
    let mut registry = AdapterRegistry::new();
    let statics: Vec<AdapterEntry> = vec![
        ecovla_openvla_oft::entry(),
        ecovla_pi05::entry(),
        ecovla_cogact::entry(),
    ];
    for adapter in statics {
        registry
            .register(adapter)
            .expect("static adapter names are distinct");
    }
    registry
}

/// The `--plugin` paths of this invocation (set once by `main`).
static CLI_PLUGINS: OnceLock<Vec<PathBuf>> = OnceLock::new();

/// Records the `--plugin` paths given on the command line.
pub fn set_cli_plugins(paths: Vec<PathBuf>) {
    let _ = CLI_PLUGINS.set(paths);
}

/// A loaded config and the policy it describes.
pub struct LoadedPolicy {
    pub config: Config,
    pub device: Device,
    pub policy: Box<dyn Policy>,
}

/// The adapters this invocation can run: the static ones and the loaded plugins.
pub struct Adapters {
    pub registry: AdapterRegistry,
    pub plugins: Vec<PluginLibrary>,
}

/// The static registry plus the `--plugin` libraries and `config_plugin` (a config's
/// `[plugin] path`), each loaded once.
pub fn adapters(config_plugin: Option<&Path>) -> anyhow::Result<Adapters> {
    let cli = CLI_PLUGINS.get().map(Vec::as_slice).unwrap_or(&[]);
    adapters_with(cli, config_plugin)
}

fn adapters_with(cli: &[PathBuf], config_plugin: Option<&Path>) -> anyhow::Result<Adapters> {
    let mut registry = static_registry();
    let mut plugins: Vec<PluginLibrary> = Vec::new();
    for path in cli.iter().map(PathBuf::as_path).chain(config_plugin) {
        if plugins.iter().any(|p| p.path() == path) {
            continue;
        }
        let plugin = PluginLibrary::load(path)?;
        registry
            .register(plugin.entry())
            .with_context(|| format!("registering the plugin {}", path.display()))?;
        plugins.push(plugin);
    }
    Ok(Adapters { registry, plugins })
}

/// Reads `path` and builds its policy.
pub fn load_policy(path: &Path) -> anyhow::Result<LoadedPolicy> {
    let config = Config::load(path)?;
    build_policy(config)
}

/// Builds the policy of an already loaded (possibly modified) config.
pub fn build_policy(config: Config) -> anyhow::Result<LoadedPolicy> {
    let adapters = adapters(config.plugin.as_ref().map(|p| p.path.as_path()))?;
    let entry = adapters.registry.get(&config.model.adapter)?;
    let device = config
        .model
        .open_device()
        .with_context(|| format!("opening `model.device = {:?}`", config.model.device))?;
    let policy: Box<dyn Policy> = match &entry.origin {
        AdapterOrigin::Static => {
            let build = entry
                .build
                .ok_or_else(|| anyhow!("adapter `{}` cannot build a policy", entry.name))?;
            build(&config, device.clone())
                .with_context(|| format!("building the `{}` policy", entry.name))?
        }
        AdapterOrigin::Plugin { path } => {
            let plugin = adapters
                .plugins
                .iter()
                .find(|p| p.path() == path)
                .expect("every plugin entry comes from a loaded library");
            // The plugin opens its own device from the same `[model]` keys.
            Box::new(plugin.create(&config)?)
        }
    };
    Ok(LoadedPolicy {
        config,
        device,
        policy,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_plugin_is_an_error_naming_it() {
        let err = adapters_with(&["/nope/libx.so".into()], None)
            .err()
            .expect("missing plugin");
        assert_eq!(err.to_string(), "plugin /nope/libx.so: no such file");
    }

    #[test]
    fn without_plugins_the_static_registry_is_used() {
        let a = adapters_with(&[], None).unwrap();
        assert!(a.plugins.is_empty());
        assert_eq!(a.registry.len(), static_registry().len());
    }
}
