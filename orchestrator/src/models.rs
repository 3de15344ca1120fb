//! The models a process has loaded, shared by every episode that names them: a π0 checkpoint
//! or a planner checkpoint is read from disk and laid out for this CPU once per process (per
//! folder), not once per episode. The 3.3B preset is ~8 GB of weights; an API server or an
//! evaluation of many episodes would otherwise read and re-pack them before each.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::Context;
use planner::vlm::progress::ProgressJudge;
use planner::vlm::VlmPlanner;

/// One folder's model, loaded at most once: its own lock, so that episodes starting together
/// wait for one load of it while other folders' models stay at hand.
type Slot<T> = Arc<Mutex<Option<Arc<T>>>>;

/// Loaded checkpoints by folder.
#[derive(Default)]
pub struct Models {
    policies: Mutex<HashMap<PathBuf, Slot<low_level::Policy>>>,
    planners: Mutex<HashMap<PathBuf, Slot<VlmPlanner>>>,
    judges: Mutex<HashMap<PathBuf, Slot<ProgressJudge>>>,
    loads: AtomicUsize,
}

impl Models {
    pub fn new() -> Models {
        Models::default()
    }

    /// The π0 policy in `dir`, loaded on first use.
    pub fn policy(&self, dir: &Path) -> anyhow::Result<Arc<low_level::Policy>> {
        self.cached(&self.policies, dir, true, || {
            low_level::Policy::load(dir, &low_level::device::default())
                .with_context(|| format!("loading the π0 checkpoint in {}", dir.display()))
        })
    }

    /// The VLM planner in `dir`, loaded on first use, its answers held to the world's grammar.
    pub fn planner(&self, dir: &Path) -> anyhow::Result<Arc<VlmPlanner>> {
        self.cached(&self.planners, dir, true, || {
            VlmPlanner::load(dir)
                .and_then(|p| p.with_grammar(&crate::planners::grammar()))
                .with_context(|| format!("loading the planner checkpoint {}", dir.display()))
        })
    }

    /// A progress judge on the VLM in `dir` (the same load as [`planner`](Self::planner)).
    pub fn progress_judge(&self, dir: &Path) -> anyhow::Result<Arc<ProgressJudge>> {
        let vlm = self.planner(dir)?;
        // Built from a planner already loaded: no second read.
        self.cached(&self.judges, dir, false, || {
            ProgressJudge::new(vlm, &crate::planners::grammar())
                .with_context(|| format!("the progress questions of {}", dir.display()))
        })
    }

    /// Checkpoints read from disk so far (each folder counts once).
    pub fn loads(&self) -> usize {
        self.loads.load(Ordering::Relaxed)
    }

    fn cached<T>(
        &self,
        all: &Mutex<HashMap<PathBuf, Slot<T>>>,
        dir: &Path,
        reads_disk: bool,
        load: impl FnOnce() -> anyhow::Result<T>,
    ) -> anyhow::Result<Arc<T>> {
        // Two spellings of one folder share a slot.
        let key = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
        let slot = lock(all).entry(key).or_default().clone();
        let mut slot = lock(&slot);
        if let Some(m) = slot.as_ref() {
            return Ok(m.clone());
        }
        // A failed load leaves the slot empty: the next episode tries again.
        let m = Arc::new(load()?);
        if reads_disk {
            self.loads.fetch_add(1, Ordering::Relaxed);
            tracing::info!("loaded {} (kept for later episodes)", dir.display());
        }
        *slot = Some(m.clone());
        Ok(m)
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}
