//! Parsed model documents, shared by the plan and predict endpoints.
//!
//! An identified model is stored as JSON text (about 100 kB for the default RBF network, more
//! for larger ones); parsing it costs far more than a plan with a small budget. [`ModelCache`]
//! keeps the parsed [`ModelDocument`]s of the most recently used `(robot, version)` pairs behind
//! `Arc`s, so a plan request shares the parsed model and never copies it.
//!
//! Versions are never reused while a robot exists, so an entry can only go stale when its model
//! or robot is deleted (a robot deleted and registered again restarts at version 1). Every such
//! change calls [`ModelCache::invalidate_robot`], which also bumps a generation counter: a
//! request that read a model from the store *before* an invalidation does not put it into the
//! cache afterwards ([`ModelCache::insert`] with the generation it started from), so a
//! concurrent delete can never leave a deleted model behind.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};

use crate::identify::model::ModelDocument;
use crate::store::RobotId;

/// How many parsed models are kept by default.
pub const DEFAULT_CAPACITY: usize = 16;

/// A small least-recently-used cache of parsed model documents; see the module documentation.
pub struct ModelCache {
    capacity: usize,
    inner: Mutex<Inner>,
}

#[derive(Default)]
struct Inner {
    generation: u64,
    clock: u64,
    entries: HashMap<(RobotId, i64), Entry>,
}

struct Entry {
    document: Arc<ModelDocument>,
    last_used: u64,
}

impl ModelCache {
    /// A cache of at most `capacity` documents (at least one).
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity: capacity.max(1),
            inner: Mutex::new(Inner::default()),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // Every critical section leaves the map consistent, so a poisoned lock is still usable.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The current generation: read it before loading a model from the store.
    pub fn generation(&self) -> u64 {
        self.lock().generation
    }

    /// The parsed document of one model version, if cached.
    pub fn get(&self, robot: &RobotId, version: i64) -> Option<Arc<ModelDocument>> {
        let mut inner = self.lock();
        inner.clock += 1;
        let now = inner.clock;
        let entry = inner.entries.get_mut(&(robot.clone(), version))?;
        entry.last_used = now;
        Some(entry.document.clone())
    }

    /// Caches a document loaded while the cache was at `generation`; does nothing if an
    /// invalidation happened since. Evicts the least recently used entry when full.
    pub fn insert(
        &self,
        robot: &RobotId,
        version: i64,
        document: Arc<ModelDocument>,
        generation: u64,
    ) {
        let mut inner = self.lock();
        if inner.generation != generation {
            return;
        }
        let key = (robot.clone(), version);
        if !inner.entries.contains_key(&key) && inner.entries.len() >= self.capacity {
            let oldest = inner
                .entries
                .iter()
                .min_by_key(|(_, e)| e.last_used)
                .map(|(k, _)| k.clone());
            if let Some(oldest) = oldest {
                inner.entries.remove(&oldest);
            }
        }
        inner.clock += 1;
        let last_used = inner.clock;
        inner.entries.insert(
            key,
            Entry {
                document,
                last_used,
            },
        );
    }

    /// Forgets every model of `robot` (after a model or the robot was deleted or replaced).
    pub fn invalidate_robot(&self, robot: &RobotId) {
        let mut inner = self.lock();
        inner.generation += 1;
        inner.entries.retain(|(r, _), _| r != robot);
    }

    /// Number of cached documents.
    pub fn len(&self) -> usize {
        self.lock().entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl Default for ModelCache {
    fn default() -> Self {
        Self::new(DEFAULT_CAPACITY)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn document() -> Arc<ModelDocument> {
        let text = include_str!("../../fixtures/models/food-robot-6dof.json");
        Arc::new(ModelDocument::from_json(text).unwrap())
    }

    fn id(s: &str) -> RobotId {
        RobotId::parse(s).unwrap()
    }

    #[test]
    fn keeps_the_most_recently_used() {
        let cache = ModelCache::new(2);
        let doc = document();
        let g = cache.generation();
        cache.insert(&id("a"), 1, doc.clone(), g);
        cache.insert(&id("a"), 2, doc.clone(), g);
        assert!(cache.get(&id("a"), 1).is_some());
        cache.insert(&id("b"), 1, doc.clone(), g);
        assert_eq!(cache.len(), 2);
        assert!(
            cache.get(&id("a"), 2).is_none(),
            "the least recently used goes"
        );
        assert!(cache.get(&id("a"), 1).is_some());
        assert!(cache.get(&id("b"), 1).is_some());
    }

    #[test]
    fn an_invalidation_drops_the_robot_and_refuses_loads_that_started_before_it() {
        let cache = ModelCache::default();
        let doc = document();
        let before = cache.generation();
        cache.insert(&id("a"), 1, doc.clone(), before);
        cache.insert(&id("b"), 1, doc.clone(), before);
        cache.invalidate_robot(&id("a"));
        assert!(cache.get(&id("a"), 1).is_none());
        assert!(cache.get(&id("b"), 1).is_some());
        // A load that read the store before the invalidation is not cached.
        cache.insert(&id("a"), 1, doc.clone(), before);
        assert!(cache.get(&id("a"), 1).is_none());
        cache.insert(&id("a"), 1, doc, cache.generation());
        assert!(cache.get(&id("a"), 1).is_some());
    }
}
