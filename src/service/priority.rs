//! Thread scheduling for streams before jobs (issue 20, item 5).
//!
//! Two levers, each per thread (Linux gives every thread its own scheduling attributes):
//! - identification and reaching threads run at nice 19, so that a tick that becomes
//!   runnable takes the core from a GP fit instead of queueing behind it;
//! - threads on a tick's path (the session actors, the runtime's workers) ask EEVDF
//!   (Linux ≥ 6.12) for a short time slice. A woken thread whose slice is short has an
//!   early virtual deadline, so it preempts a thread on the default slice (0.7 ms × (1 +
//!   log₂ CPUs)) instead of waiting for that slice to end. A tick's work is 0.1 ms, well
//!   inside the slice asked for.
//!
//! Neither needs a privilege. Where a call is refused (another OS, an older kernel, a
//! seccomp profile), the thread runs on as it is and the refusal is logged once.

use std::sync::atomic::{AtomicBool, Ordering};

/// The time slice asked for on a tick's path: the shortest that EEVDF grants (0.1 ms).
pub const TICK_SLICE_NS: u64 = 100_000;

/// The slice asked for: [`TICK_SLICE_NS`], or `FESARM_TICK_SLICE_US` (0 leaves the
/// kernel's default, for comparing the two on one machine).
fn tick_slice_ns() -> u64 {
    static SLICE: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    *SLICE.get_or_init(|| {
        std::env::var("FESARM_TICK_SLICE_US")
            .ok()
            .and_then(|v| v.trim().parse::<u64>().ok())
            .map_or(TICK_SLICE_NS, |us| us.saturating_mul(1000))
    })
}

/// Give the calling thread the lowest scheduling priority (nice 19).
pub fn lower_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: gettid and setpriority take no pointers; they change only this thread's
    // nice value.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        if libc::setpriority(libc::PRIO_PROCESS, tid, 19) != 0 {
            warn_once(&LOWER_REFUSED, "could not lower a job thread's priority");
        }
    }
}

/// Ask for a [`TICK_SLICE_NS`] time slice on the calling thread (`sched_setattr` with
/// `SCHED_OTHER` and `sched_runtime`, which EEVDF reads as the slice).
pub fn short_slice() {
    let slice_ns = tick_slice_ns();
    if slice_ns == 0 {
        return;
    }
    #[cfg(target_os = "linux")]
    {
        /// `struct sched_attr` of `sched_setattr(2)`, version 1 (56 bytes).
        #[repr(C)]
        struct SchedAttr {
            size: u32,
            policy: u32,
            flags: u64,
            nice: i32,
            priority: u32,
            runtime_ns: u64,
            deadline_ns: u64,
            period_ns: u64,
            util_min: u32,
            util_max: u32,
        }
        let attr = SchedAttr {
            size: std::mem::size_of::<SchedAttr>() as u32,
            policy: libc::SCHED_OTHER as u32,
            flags: 0,
            nice: 0,
            priority: 0,
            runtime_ns: slice_ns,
            deadline_ns: 0,
            period_ns: 0,
            util_min: 0,
            util_max: 0,
        };
        // SAFETY: `attr` is a valid, initialised sched_attr that outlives the call; pid 0
        // is the calling thread; the kernel only reads `size` bytes of it.
        let r = unsafe { libc::syscall(libc::SYS_sched_setattr, 0, &attr as *const SchedAttr, 0) };
        if r != 0 {
            warn_once(
                &SLICE_REFUSED,
                "could not ask for a short time slice on a tick thread (Linux ≥ 6.12)",
            );
        }
    }
}

static LOWER_REFUSED: AtomicBool = AtomicBool::new(false);
static SLICE_REFUSED: AtomicBool = AtomicBool::new(false);

fn warn_once(flag: &AtomicBool, what: &'static str) {
    if !flag.swap(true, Ordering::Relaxed) {
        tracing::warn!(error = %std::io::Error::last_os_error(), "{what}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The slice asked for is the one the thread then has (where the kernel grants it).
    #[cfg(target_os = "linux")]
    #[test]
    fn a_short_slice_is_granted_to_the_calling_thread_only() {
        let read = || std::fs::read_to_string("/proc/thread-self/sched").ok();
        let slice_ns = |text: &str| -> Option<u64> {
            let line = text.lines().find(|l| l.starts_with("se.slice"))?;
            let v = line.split(':').nth(1)?.trim();
            v.split('.').next()?.parse().ok()
        };
        let Some(before) = read().as_deref().and_then(slice_ns) else {
            println!("skipped: /proc/thread-self/sched has no se.slice on this kernel");
            return;
        };
        let after = std::thread::spawn(move || {
            short_slice();
            read().as_deref().and_then(slice_ns)
        })
        .join()
        .ok()
        .flatten();
        if SLICE_REFUSED.load(Ordering::Relaxed) {
            println!("skipped: this kernel refused a custom slice");
            return;
        }
        assert_eq!(after, Some(TICK_SLICE_NS));
        assert_eq!(read().as_deref().and_then(slice_ns), Some(before));
    }
}
