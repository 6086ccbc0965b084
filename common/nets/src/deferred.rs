//! Gradients a network computes itself instead of through autograd (tch has no custom autograd
//! functions). Its forward pass detaches a *boundary* tensor and records how to turn the
//! gradient at that boundary into its weights' gradients; the optimiser asks autograd for the
//! boundary's gradient along with the other parameters' and then runs the record
//! (`learner::adam::Adam::minimise`).

use std::sync::{Arc, Mutex};

use tch::Tensor;

/// Records kept at most; older ones (of losses that were never minimised) are dropped.
const MAX_PENDING: usize = 4;

/// The weights' gradients from the boundary's: `(parameter, gradient)` pairs.
pub type Finish = Box<dyn FnOnce(&Tensor) -> Vec<(Tensor, Tensor)> + Send>;

/// One forward pass whose weight gradients are still to be computed.
pub struct Deferred {
    /// A leaf that requires grad, from which the rest of the network was computed.
    pub boundary: Tensor,
    pub finish: Finish,
}

/// The records of one network's forward passes since the optimiser last took them (shared by
/// the network, which pushes, and its optimiser, which takes).
#[derive(Clone, Default)]
pub struct DeferredGrads(Arc<Mutex<Vec<Deferred>>>);

impl std::fmt::Debug for DeferredGrads {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "DeferredGrads({} pending)", self.len())
    }
}

impl DeferredGrads {
    pub fn push(&self, record: Deferred) {
        let mut pending = self.0.lock().expect("deferred gradients");
        if pending.len() >= MAX_PENDING {
            pending.remove(0);
        }
        pending.push(record);
    }

    /// Every record, oldest first, leaving none.
    pub fn take(&self) -> Vec<Deferred> {
        std::mem::take(&mut *self.0.lock().expect("deferred gradients"))
    }

    pub fn len(&self) -> usize {
        self.0.lock().expect("deferred gradients").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
