//! Shared-memory bookkeeping of a pipeline: its iceoryx2 nodes, reaping what dead processes
//! left behind, and how much shared memory the pipeline maps.

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use x2c_shared::bus::{iceoryx_config, is_shm_of, Ipc};

/// An iceoryx2 node of the pipeline.
#[derive(Debug, Clone, serde::Serialize)]
pub struct NodeInfo {
    pub name: String,
    pub pid: u32,
    pub alive: bool,
}

/// Lists the pipeline's nodes.
pub fn nodes(pipeline: &str) -> Vec<NodeInfo> {
    let cfg = iceoryx_config(pipeline);
    let mut out = Vec::new();
    let _ = Node::<Ipc>::list(&cfg, |state| {
        let (view_id, details, alive) = match &state {
            NodeState::Alive(v) => (*v.id(), v.details().clone(), true),
            NodeState::Dead(v) => (*v.id(), v.details().clone(), false),
            _ => return CallbackProgression::Continue,
        };
        let pid = view_id.pid::<Ipc>().map(|p| p.value() as u32).unwrap_or(0);
        let name = details.map(|d| d.name().to_string()).unwrap_or_default();
        out.push(NodeInfo { name, pid, alive });
        CallbackProgression::Continue
    });
    out
}

/// Removes the resources of the pipeline's dead nodes (a SIGKILLed stage leaves its ports,
/// connections and data segments). Returns how many nodes were reaped.
pub fn reap_dead_nodes(pipeline: &str) -> usize {
    let cfg = iceoryx_config(pipeline);
    let mut dead = Vec::new();
    let _ = Node::<Ipc>::list(&cfg, |state| {
        if let NodeState::Dead(v) = state {
            dead.push(v);
        }
        CallbackProgression::Continue
    });
    dead.into_iter()
        .filter(|v| v.clone().try_remove_stale_resources().is_ok())
        .count()
}

/// Shared memory of a pipeline under /dev/shm.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct ShmUsage {
    pub files: usize,
    /// Sum of the objects' sizes: what the processes map.
    pub mapped_bytes: u64,
    /// Pages actually backed by memory (shared memory is allocated on first touch).
    pub resident_bytes: u64,
}

pub fn shm_usage(pipeline: &str) -> ShmUsage {
    use std::os::unix::fs::MetadataExt;
    let mut u = ShmUsage::default();
    let Ok(dir) = std::fs::read_dir("/dev/shm") else {
        return u;
    };
    for e in dir.flatten() {
        if !is_shm_of(&e.file_name().to_string_lossy(), pipeline) {
            continue;
        }
        if let Ok(m) = e.metadata() {
            u.files += 1;
            u.mapped_bytes += m.len();
            u.resident_bytes += m.blocks() * 512;
        }
    }
    u
}

/// What [`remove_leftovers`] found and removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Leftovers {
    /// Dead nodes whose resources were reaped.
    pub dead_nodes: usize,
    /// iceoryx2's global management segment was removed.
    pub global_segment: bool,
    /// Live nodes of other processes (a monitor, a recorder): the segment is theirs too, kept.
    pub live_nodes: usize,
}

/// After a set has stopped (`x2c up` returning, a demo's end): removes what it leaves in its
/// domain, so `x2c down` leaves nothing in /dev/shm or the runtime directory - the resources of
/// dead nodes, iceoryx2's global management segment (a node counter iceoryx2 creates per
/// prefix and never removes), the configs a swap wrote (`regress.gen<N>.toml`), and the
/// runtime directory once that was all it held (a demo's config and log stay). The state
/// file lives elsewhere ([`x2c_shared::config::state_dir`]): it must outlive the set.
///
/// Nothing is removed while any process still has a live node in the domain: the segment is
/// shared by every node of the prefix.
pub fn remove_leftovers(domain: &str) -> Leftovers {
    let swept = x2c_shared::bus::sweep::remove_unused(domain);
    let out = Leftovers {
        dead_nodes: swept.dead_nodes,
        global_segment: swept.global_segment,
        live_nodes: swept.live_nodes,
    };
    if out.live_nodes > 0 {
        return out;
    }
    let dir = x2c_shared::config::runtime_dir(domain);
    if let Ok(entries) = std::fs::read_dir(&dir) {
        for e in entries.flatten() {
            let name = e.file_name();
            let name = name.to_string_lossy();
            if name.starts_with("regress.gen") && name.ends_with(".toml") {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    // Only if empty: whatever else is there is someone's (a demo's log, a user's file).
    let _ = std::fs::remove_dir(&dir);
    out
}
