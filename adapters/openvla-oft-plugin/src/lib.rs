//! The OpenVLA-OFT adapter exported as an ecovla plugin: `cargo build -p
//! ecovla-openvla-oft-plugin` gives `libecovla_openvla_oft_plugin.so`, which `ecovla
//! --plugin` loads. A thin crate of its own, so the adapter crate stays a plain rlib that
//! the `ecovla` binary links statically without an exported entry symbol.

ecovla_plugin::export_plugin!(ecovla_openvla_oft::descriptor);
