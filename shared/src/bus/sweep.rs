//! What a process leaves in `/dev/shm` when it ends: iceoryx2 creates one global management
//! segment per domain (a node counter) with the first node and never removes it, so every
//! pipeline name ever used left a file behind (a bench, a test's actuator, a collect run).
//!
//! [`Bus::open_on`](super::Bus::open_on) notes the domain of each node it makes; when the
//! process ends, [`crate::exit::main`] calls [`sweep_opened`], which removes each such
//! domain's segment once no live node is left in it - the last process of a domain to end
//! cleans up after all of them. While any node of the domain lives (a running set, a
//! monitor, a recorder), nothing is touched: the segment is shared by every node of the
//! prefix.

use std::collections::BTreeSet;
use std::sync::Mutex;

use iceoryx2::prelude::*;

use super::{iceoryx_config, Ipc};

static OPENED: Mutex<BTreeSet<String>> = Mutex::new(BTreeSet::new());

/// Notes that this process made a node in `domain`.
pub(super) fn opened(domain: &str) {
    let mut set = OPENED.lock().unwrap_or_else(|e| e.into_inner());
    if !set.contains(domain) {
        set.insert(domain.to_string());
    }
}

/// What [`remove_unused`] found and did in one domain.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Swept {
    /// Dead nodes whose resources were reaped (a SIGKILLed process leaves its ports,
    /// connections and data segments).
    pub dead_nodes: usize,
    /// Live nodes (or nodes of another user, which cannot be checked): the segment is kept.
    pub live_nodes: usize,
    /// The global management segment was removed.
    pub global_segment: bool,
}

/// Reaps the dead nodes of `domain`, then removes its global management segment if no live
/// node is left.
pub fn remove_unused(domain: &str) -> Swept {
    let cfg = iceoryx_config(domain);
    let mut out = Swept::default();
    let mut dead = Vec::new();
    let _ = Node::<Ipc>::list(&cfg, |state| {
        match state {
            NodeState::Dead(v) => dead.push(v),
            NodeState::Alive(_) | NodeState::Inaccessible(_) | NodeState::Undefined(_) => {
                out.live_nodes += 1
            }
        }
        CallbackProgression::Continue
    });
    out.dead_nodes = dead
        .into_iter()
        .filter(|v| v.clone().try_remove_stale_resources().is_ok())
        .count();
    if out.live_nodes > 0 {
        return out;
    }
    // SAFETY: iceoryx2 asks that no process use the domain while its segment is removed; no
    // live node is left in it (checked just above), and every x2c process makes a node (here,
    // in `Bus::open_on`) before it uses anything else of the domain. One that starts in
    // between makes a fresh segment (a counter at 0: node ids stay unique through their pid
    // and creation time).
    out.global_segment =
        unsafe { iceoryx2::testing::remove_global_mgmt_segment::<Ipc>(&cfg) }.unwrap_or(false);
    out
}

/// [`remove_unused`] of one domain when dropped: for code that opens a domain of its own
/// outside [`crate::exit::main`] (a test binary, an in-process bench), whose process would
/// otherwise leave the domain's segment behind. It must drop after the domain's buses
/// (declared first in a function, as the last field of a struct): while a node lives, nothing
/// is removed.
pub struct SweepOnDrop(pub String);

impl Drop for SweepOnDrop {
    fn drop(&mut self) {
        remove_unused(&self.0);
    }
}

/// [`remove_unused`] for every domain this process made a node in. Called once the process's
/// work is done and its buses are dropped ([`crate::exit::main`]).
pub fn sweep_opened() {
    let domains = std::mem::take(&mut *OPENED.lock().unwrap_or_else(|e| e.into_inner()));
    for d in domains {
        let s = remove_unused(&d);
        if s.global_segment || s.dead_nodes > 0 {
            tracing::debug!(
                domain = %d,
                dead_nodes = s.dead_nodes,
                global_segment = s.global_segment,
                "shared memory of the domain swept"
            );
        }
    }
}
