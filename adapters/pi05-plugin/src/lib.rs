//! The π0.5 adapter exported as an ecovla plugin: `cargo build -p ecovla-pi05-plugin` gives
//! `libecovla_pi05_plugin.so`, which `ecovla --plugin` loads. π0.5 is the sampling expert
//! among the seed adapters, so this is the plugin through which `ecovla forward --noise`
//! fixes a flow-matching run's initial noise. A thin crate of its own, like
//! `adapters/openvla-oft-plugin`, so the adapter crate stays a plain rlib.

ecovla_plugin::export_plugin!(ecovla_pi05::descriptor);
