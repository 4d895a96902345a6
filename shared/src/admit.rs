//! Who may drive the robot (the actuator, and a bridge that sends control vectors to another
//! host's actuator). Any process can open the controls service and publish vectors on
//! it; under a supervisor (`--supervisor-pid`) the actuator follows only the regress process
//! that supervisor started - a child of the supervisor running the `x2c-regress` binary, which
//! in a swap includes the replacement (it publishes only from the handover on) - or the
//! supervisor itself (`x2c collect` publishes the poses it collects). Vectors from anyone else
//! are ignored before they are counted or logged (telemetry `foreign`), so neither their values
//! nor their sequence numbers reach the envelope or the counters.
//!
//! The publisher's process comes from iceoryx2's registry of the service's publishers
//! ([`crate::bus::Origin`]); its parent and binary from `/proc`. A verdict is taken once per
//! publisher port. Run by hand (no supervisor), the actuator follows any publisher, as it always
//! did: that is how a test or a lab tool drives it directly.
//!
//! On a multi-host set whose regress stage runs on another host, the vectors reach the
//! actuator through this host's bridge, so the admitted child is `x2c-bridge`; the bridge on
//! the regress host applies the same rule to what it sends (only its supervisor's regress).

use std::collections::HashMap;
use std::path::Path;

use crate::bus::Origin;

/// Decides which publishers' control vectors may drive the robot (see the module docs); the
/// verdict is taken once per publisher port and remembered.
pub struct Admission {
    supervisor: Option<u32>,
    /// The binary of the supervisor's child that publishes the vectors.
    publisher: &'static str,
    verdicts: HashMap<u128, bool>,
}

/// The parent of process `pid` (`/proc/<pid>/stat`, field 4; the command name before it may
/// hold spaces and parentheses, so the fields are counted after its last `)`).
pub fn parent_pid(pid: u32) -> Option<u32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(1)?.parse().ok()
}

/// The file name of the binary process `pid` runs.
pub fn binary_name(pid: u32) -> Option<String> {
    let exe = std::fs::read_link(format!("/proc/{pid}/exe")).ok()?;
    Some(Path::new(&exe).file_name()?.to_string_lossy().into_owned())
}

/// The supervised binary whose control vectors the actuator follows: `x2c-regress`, or
/// `x2c-bridge` when regress runs on another host.
pub fn controls_publisher(cfg: &crate::config::PipelineConfig) -> &'static str {
    use crate::msg::Stage;
    if cfg.host_of(Stage::Regress) == cfg.host_of(Stage::Actuate) {
        Stage::Regress.binary()
    } else {
        "x2c-bridge"
    }
}

impl Admission {
    /// Follows `supervisor`'s child running `publisher` (`x2c-regress`, or `x2c-bridge` when
    /// regress runs on another host), or the supervisor itself; anyone when unsupervised.
    pub fn new(supervisor: Option<u32>, publisher: &'static str) -> Admission {
        Admission {
            supervisor,
            publisher,
            verdicts: HashMap::new(),
        }
    }

    /// Whether a vector from `origin` may drive the robot.
    pub fn admits(&mut self, origin: &Origin) -> bool {
        let Some(sup) = self.supervisor else {
            return true;
        };
        *self.verdicts.entry(origin.port).or_insert_with(|| {
            let ok = origin.pid.is_some_and(|pid| {
                pid == sup
                    || (parent_pid(pid) == Some(sup)
                        && binary_name(pid).as_deref() == Some(self.publisher))
            });
            if !ok {
                tracing::warn!(
                    publisher_port = %format!("{:x}", origin.port),
                    pid = origin.pid,
                    expected = %self.publisher,
                    supervisor_pid = sup,
                    "ignoring control vectors from a publisher the supervisor did not start"
                );
            }
            ok
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_supervisors_regress_child_or_the_supervisor_itself_is_followed() {
        let me = std::process::id();
        let parent = parent_pid(me).expect("this process has a parent");
        // Standalone: anyone.
        let mut any = Admission::new(None, "x2c-regress");
        assert!(any.admits(&Origin {
            port: 1,
            pid: Some(4_000_000)
        }));
        // Supervised by this process: this process itself is admitted (x2c collect) ...
        let mut sup = Admission::new(Some(me), "x2c-regress");
        assert!(sup.admits(&Origin {
            port: 2,
            pid: Some(me)
        }));
        // ... a process that is not its child, or not x2c-regress, or unknown, is not.
        assert!(!sup.admits(&Origin {
            port: 3,
            pid: Some(parent)
        }));
        assert!(!sup.admits(&Origin { port: 4, pid: None }));
        let mut child = std::process::Command::new("sleep")
            .arg("30")
            .spawn()
            .unwrap();
        assert_eq!(parent_pid(child.id()), Some(me));
        assert_eq!(binary_name(child.id()).as_deref(), Some("sleep"));
        assert!(!sup.admits(&Origin {
            port: 5,
            pid: Some(child.id())
        }));
        child.kill().unwrap();
        child.wait().unwrap();
    }
}
