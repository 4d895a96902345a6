//! Time: every time stamp in x2c is CLOCK_MONOTONIC nanoseconds, so stamps taken in different
//! processes on one host compare directly (one-way latencies need no clock sync).

use std::time::Duration;

// The periods and timeouts more than one process agrees on: one home, so a stage, the
// supervisor, the bridge and the commands cannot drift apart.

/// How often a stage, the actuator's status and a bridge publish telemetry: the monitor's
/// refresh, and the granularity of `x2c status`.
pub const TELEMETRY_PERIOD: Duration = Duration::from_millis(250);
/// [`TELEMETRY_PERIOD`] in nanoseconds (for comparisons with [`monotonic_ns`] stamps).
pub const TELEMETRY_PERIOD_NS: u64 = TELEMETRY_PERIOD.as_nanos() as u64;
/// How long a control request (e-stop, reset, ...) waits for the stage on its own host: the
/// stage answers between messages, so this bounds one message's work with a wide margin.
pub const CONTROL_REQUEST_TIMEOUT: Duration = Duration::from_secs(3);
/// How long a swap request waits for the supervisor: a swap starts a replacement stage and
/// waits for its model to load (the supervisor's own limits are below it).
pub const SWAP_REQUEST_TIMEOUT: Duration = Duration::from_secs(180);

/// Nanoseconds of CLOCK_MONOTONIC.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the provided timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Converts a nanosecond interval to milliseconds (for reports).
pub fn ns_to_ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

/// Sleeps until the monotonic clock reaches `deadline_ns` (returns at once if it has passed).
pub fn sleep_until_ns(deadline_ns: u64) {
    let now = monotonic_ns();
    if deadline_ns > now {
        std::thread::sleep(std::time::Duration::from_nanos(deadline_ns - now));
    }
}

/// Tests: plays a rebooted host (16 bytes as 32 hex digits), for this process and its
/// children.
pub const BOOT_ID_ENV: &str = "X2C_TEST_BOOT_ID";

/// This boot of this machine: `/proc/sys/kernel/random/boot_id` (a UUID the kernel makes at
/// every boot) as 16 bytes; all zero where it cannot be read. Monotonic stamps are only
/// comparable within one boot, so whatever names an event across reboots carries this.
pub fn boot_id() -> [u8; 16] {
    let text = std::env::var(BOOT_ID_ENV)
        .ok()
        .or_else(|| std::fs::read_to_string("/proc/sys/kernel/random/boot_id").ok())
        .unwrap_or_default();
    let hex: Vec<u8> = text
        .bytes()
        .filter(u8::is_ascii_hexdigit)
        .map(|c| (c as char).to_digit(16).unwrap_or(0) as u8)
        .collect();
    let mut out = [0u8; 16];
    for (i, pair) in hex.chunks(2).take(16).enumerate() {
        out[i] = pair[0] << 4 | pair.get(1).copied().unwrap_or(0);
    }
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn monotonic_increases() {
        let a = super::monotonic_ns();
        let b = super::monotonic_ns();
        assert!(b >= a && a > 0);
    }

    #[test]
    fn the_boot_id_is_read_and_stable() {
        let a = super::boot_id();
        assert_ne!(a, [0; 16], "/proc/sys/kernel/random/boot_id");
        assert_eq!(a, super::boot_id());
    }
}
