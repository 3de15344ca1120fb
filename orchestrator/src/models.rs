//! The models a process has loaded, shared by every episode that names them: a π0 checkpoint
//! or a planner checkpoint is read from disk and laid out for this CPU once per process (per
//! folder), not once per episode. The 3.3B preset is ~8 GB of weights; an API server or an
//! evaluation of many episodes would otherwise read and re-pack them before each.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::Context;
use planner::vlm::VlmPlanner;

/// Loaded checkpoints by folder.
#[derive(Default)]
pub struct Models {
    policies: Mutex<HashMap<PathBuf, Arc<low_level::Policy>>>,
    planners: Mutex<HashMap<PathBuf, Arc<VlmPlanner>>>,
    loads: std::sync::atomic::AtomicUsize,
}

impl Models {
    pub fn new() -> Models {
        Models::default()
    }

    /// The π0 policy in `dir`, loaded on first use. Loading holds the lock, so episodes that
    /// start together wait for one load rather than making several.
    pub fn policy(&self, dir: &Path) -> anyhow::Result<Arc<low_level::Policy>> {
        let mut all = lock(&self.policies);
        if let Some(p) = all.get(&key(dir)) {
            return Ok(p.clone());
        }
        let policy = low_level::Policy::load(dir, &low_level::device::default())
            .with_context(|| format!("loading the π0 checkpoint in {}", dir.display()))?;
        self.loaded(dir);
        let policy = Arc::new(policy);
        all.insert(key(dir), policy.clone());
        Ok(policy)
    }

    /// The VLM planner in `dir`, loaded on first use.
    pub fn planner(&self, dir: &Path) -> anyhow::Result<Arc<VlmPlanner>> {
        let mut all = lock(&self.planners);
        if let Some(p) = all.get(&key(dir)) {
            return Ok(p.clone());
        }
        let planner = VlmPlanner::load(dir)
            .with_context(|| format!("loading the planner checkpoint {}", dir.display()))?;
        self.loaded(dir);
        let planner = Arc::new(planner);
        all.insert(key(dir), planner.clone());
        Ok(planner)
    }

    /// Checkpoints read from disk so far (each folder counts once).
    pub fn loads(&self) -> usize {
        self.loads.load(std::sync::atomic::Ordering::Relaxed)
    }

    fn loaded(&self, dir: &Path) {
        self.loads
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        tracing::info!("loaded {} (kept for later episodes)", dir.display());
    }
}

/// Two spellings of one folder share an entry.
fn key(dir: &Path) -> PathBuf {
    dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf())
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}
