//! Seeded weight initialisation that holds when several trainings share a process.
//!
//! burn's CPU backend keeps one random generator per process (`Device::seed` replaces it), and
//! a module's parameters are drawn from it lazily, at their first use, i.e. during the first
//! forward pass. Two trainings in one process (`evaluate --jobs 2` trains folds on threads; the
//! test harness runs tests on threads) would interleave their draws, so a fold's initial weights
//! would depend on the other fold's timing, not only on its seed. [`SeededInit`] holds one
//! process-wide lock from seeding until every parameter is drawn. Within it the draws happen
//! in the order they did before the lock existed (the first forward pass), so a training that
//! ran alone then gives the same weights now.

use std::sync::{Mutex, MutexGuard, PoisonError};

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Bool, Device, Int, Tensor};

static INIT: Mutex<()> = Mutex::new(());

/// The generator is seeded and this process's other initialisations wait until
/// [`SeededInit::finish`] (or the value is dropped).
#[must_use = "the lock is released when this is dropped: keep it until the parameters are drawn"]
#[derive(Debug)]
pub struct SeededInit {
    _lock: MutexGuard<'static, ()>,
}

impl SeededInit {
    /// Takes the lock, then seeds the backend's generator.
    pub fn new(device: &Device, seed: u64) -> Self {
        let lock = INIT.lock().unwrap_or_else(PoisonError::into_inner);
        device.seed(seed);
        Self { _lock: lock }
    }

    /// Draws every parameter of `module` the forward pass has not drawn yet (in declaration
    /// order), then releases the lock.
    pub fn finish<M: Module>(self, module: &M) {
        module.visit(&mut Materialise);
    }
}

/// Reads every parameter, which runs its pending lazy initialisation.
struct Materialise;

impl ModuleVisitor for Materialise {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let _ = param.val();
    }

    fn visit_int<const D: usize>(&mut self, param: &Param<Tensor<D, Int>>) {
        let _ = param.val();
    }

    fn visit_bool<const D: usize>(&mut self, param: &Param<Tensor<D, Bool>>) {
        let _ = param.val();
    }
}
