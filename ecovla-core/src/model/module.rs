//! Walking a model: every parameter (to prepare it for a device) and every prunable block
//! (to list them for the engine) through one [`Module::visit`] per type, so a model lists
//! its layers once, in one place, and nothing counts block indices by hand.
//!
//! ```text
//! backbone.visit ─► projector.visit ─► v.param(weight), v.param(bias)
//!                └► layers[l].visit ─► attn.visit ─► v.block(attn), v.param(q) …
//!                                   └► mlp.visit  ─► v.block(mlp),  v.param(gate_up) …
//! ```
//! [`prepare`] runs a visitor that prepares each parameter; [`enumerate_blocks`] one that
//! numbers the blocks in visiting order (the order of patterns, energies and dumps) and
//! returns their descriptors.

use ecovla_kernels::{Device, Packing, Param, Weight};

use super::block::PrunableBlock;
use crate::eap::{BlockDescriptor, BlockId};
use crate::error::ModelError;

/// What a [`Module`] shows a visitor.
pub trait ModuleVisitor {
    /// A parameter of the module.
    fn param(&mut self, p: &mut dyn Param) -> Result<(), ModelError>;
    /// A prunable block (visited before its own parameters).
    fn block(&mut self, b: &mut dyn PrunableBlock) -> Result<(), ModelError> {
        let _ = b;
        Ok(())
    }
}

/// A part of a model: it shows every parameter and prunable block it owns, in a fixed
/// order.
pub trait Module {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError>;
}

impl Module for Weight {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        v.param(self)
    }
}

impl Module for ecovla_kernels::GateUp {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        v.param(self)
    }
}

impl<M: Module> Module for Option<M> {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        match self {
            Some(m) => m.visit(v),
            None => Ok(()),
        }
    }
}

impl<M: Module> Module for [M] {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.iter_mut().try_for_each(|m| m.visit(v))
    }
}

impl<M: Module, const N: usize> Module for [M; N] {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.as_mut_slice().visit(v)
    }
}

impl<M: Module> Module for Vec<M> {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.as_mut_slice().visit(v)
    }
}

/// Prepares every parameter of `module` for `device` with `packing` (see
/// [`Param::prepare`]); returns the bytes the preparations hold.
pub fn prepare(
    module: &mut (impl Module + ?Sized),
    device: &Device,
    packing: Packing,
) -> Result<usize, ModelError> {
    struct Prepare<'d> {
        device: &'d Device,
        packing: Packing,
        bytes: usize,
    }
    impl ModuleVisitor for Prepare<'_> {
        fn param(&mut self, p: &mut dyn Param) -> Result<(), ModelError> {
            p.prepare(self.device, self.packing)
                .map_err(ModelError::kernel(format!("preparing `{}`", p.name())))?;
            self.bytes += p.prepared_bytes();
            Ok(())
        }
    }
    let mut v = Prepare {
        device,
        packing,
        bytes: 0,
    };
    module.visit(&mut v)?;
    Ok(v.bytes)
}

/// Numbers the prunable blocks of `module` in visiting order and returns their
/// descriptors (index `i` is the block with [`BlockId`] `i`).
pub fn enumerate_blocks(
    module: &mut (impl Module + ?Sized),
) -> Result<Vec<BlockDescriptor>, ModelError> {
    struct Enumerate(Vec<BlockDescriptor>);
    impl ModuleVisitor for Enumerate {
        fn param(&mut self, _: &mut dyn Param) -> Result<(), ModelError> {
            Ok(())
        }
        fn block(&mut self, b: &mut dyn PrunableBlock) -> Result<(), ModelError> {
            b.set_id(BlockId::new(self.0.len()));
            self.0.push(b.descriptor().clone());
            Ok(())
        }
    }
    let mut v = Enumerate(Vec::new());
    module.visit(&mut v)?;
    Ok(v.0)
}

/// Every parameter of `module` with the bytes its preparation holds, in visiting order
/// (memory reports, and tests that a model prepares everything it reads).
pub fn parameters(module: &mut (impl Module + ?Sized)) -> Result<Vec<(String, usize)>, ModelError> {
    struct List(Vec<(String, usize)>);
    impl ModuleVisitor for List {
        fn param(&mut self, p: &mut dyn Param) -> Result<(), ModelError> {
            self.0.push((p.name().to_string(), p.prepared_bytes()));
            Ok(())
        }
    }
    let mut v = List(Vec::new());
    module.visit(&mut v)?;
    Ok(v.0)
}
