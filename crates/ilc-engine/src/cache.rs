//! The operator cache: lifted operators per (plant point, dt, N, lead, K2), shared by every
//! batch that needs them and bounded by a memory cap (oldest entries leave first).

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use ilc_core::{CoreError, Operator};

/// What identifies an operator: the plant point, the time grid, the lead and K2 (by bit pattern).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct OperatorKey {
    /// Index of the plant in the study.
    pub plant_index: usize,
    /// Family point of the plant.
    pub point_index: u64,
    /// dt, by bit pattern.
    pub dt_bits: u64,
    /// Samples per trial.
    pub n_samples: usize,
    /// Lead: `None` for auto.
    pub lead: Option<u32>,
    /// K2 entries (column-major), by bit pattern.
    pub k2_bits: Vec<u64>,
}

/// A built operator or the reason it cannot be built (cached too, so it is reported once per
/// batch without rebuilding).
pub type Built = Result<Arc<Operator>, CoreError>;

/// Approximate heap bytes of an operator: what it holds (G and [T | -S] only where its kernel
/// built them; asking for them here would build them).
pub fn operator_bytes(op: &Operator) -> usize {
    op.heap_bytes()
}

#[derive(Default)]
struct Inner {
    map: HashMap<OperatorKey, (Built, usize)>,
    order: VecDeque<OperatorKey>,
    bytes: usize,
}

/// A thread-safe operator cache under a memory cap.
///
/// An operator larger than the cap is still built and used; it just is not kept.
pub struct OperatorCache {
    cap_bytes: usize,
    inner: Mutex<Inner>,
    built: std::sync::atomic::AtomicU64,
}

impl OperatorCache {
    /// An empty cache holding at most `cap_bytes` of operators.
    pub fn new(cap_bytes: usize) -> Self {
        Self {
            cap_bytes,
            inner: Mutex::new(Inner::default()),
            built: 0.into(),
        }
    }

    /// Number of operators built so far (cache misses).
    pub fn built(&self) -> u64 {
        self.built.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The operator for `key`, building it with `build` on a miss (outside the lock, so other
    /// batches proceed; two threads may race to build the same operator, which is harmless
    /// because building is deterministic).
    pub fn get_or_build(&self, key: &OperatorKey, build: impl FnOnce() -> Built) -> Built {
        if let Some((b, _)) = self.lock().map.get(key) {
            return b.clone();
        }
        let built = build();
        self.built
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let bytes = built.as_ref().map_or(0, |op| operator_bytes(op));
        if bytes <= self.cap_bytes {
            let mut inner = self.lock();
            if !inner.map.contains_key(key) {
                while inner.bytes + bytes > self.cap_bytes {
                    let Some(old) = inner.order.pop_front() else {
                        break;
                    };
                    if let Some((_, b)) = inner.map.remove(&old) {
                        inner.bytes -= b;
                    }
                }
                inner.bytes += bytes;
                inner.order.push_back(key.clone());
                inner.map.insert(key.clone(), (built.clone(), bytes));
            }
        }
        built
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A panic while holding the lock cannot leave the map inconsistent (every update is
        // a few infallible statements), so a poisoned lock is still usable.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
}
