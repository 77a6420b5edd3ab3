//! The machine and this process, as every printed figure names them: the CPU (speed on these shared
//! VMs differs between CPUs), peak memory and CPU time.

pub use crate::engine::tuning::cpu_model;

/// This process's resource usage so far (all threads), from `getrusage`; `None` if the call fails.
fn own_usage() -> Option<libc::rusage> {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: `usage` is a valid, writable rusage; getrusage fills it or fails without writing.
    let rc = unsafe { libc::getrusage(libc::RUSAGE_SELF, usage.as_mut_ptr()) };
    // SAFETY: zero-initialised and, on success, written by the kernel: a valid rusage either way.
    (rc == 0).then(|| unsafe { usage.assume_init() })
}

/// Peak resident memory of this process so far (VmHWM), in MiB; `None` where /proc is unavailable.
///
/// Not `getrusage`'s `ru_maxrss`: Linux carries that over `execve` from the process image being
/// replaced (for a spawned child, the parent's memory), so a per-scale child would report its parent's
/// peak; VmHWM belongs to the new address space alone.
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// User + system CPU time of this process so far (all threads), in seconds.
pub fn process_cpu_s() -> Option<f64> {
    let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    own_usage().map(|u| seconds(u.ru_utime) + seconds(u.ru_stime))
}
