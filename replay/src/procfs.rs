//! Resident memory, thread and descriptor counts and CPU time of a process (the `procfs`
//! crate), and the load average (`/proc/loadavg`, read as text: the crate's `f32` would not
//! give the file's two decimals back exactly). Linux; `None` where the process is gone or a
//! file does not parse.

use ::procfs::process::Process;

/// One reading of a process.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ProcSample {
    pub rss_mb: f64,
    pub threads: u64,
    /// Open file descriptors (sockets included).
    pub fds: u64,
    /// User + system CPU time since the process started.
    pub cpu_s: f64,
}

/// `pid = None` reads this process.
pub fn sample(pid: Option<u32>) -> Option<ProcSample> {
    let process = match pid {
        None => Process::myself(),
        Some(p) => Process::new(i32::try_from(p).ok()?),
    }
    .ok()?;
    let status = process.status().ok()?;
    let stat = process.stat().ok()?;
    Some(ProcSample {
        rss_mb: status.vmrss? as f64 / 1024.0,
        threads: status.threads,
        fds: process.fd_count().map_or(0, |n| n as u64),
        cpu_s: (stat.utime + stat.stime) as f64 / ::procfs::ticks_per_second() as f64,
    })
}

/// Resident memory of this process in MiB (0 when unreadable).
pub fn rss_mb() -> f64 {
    sample(None).map_or(0.0, |s| s.rss_mb)
}

/// The 1-minute load average.
pub fn load_avg_1m() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_this_process() {
        let s = sample(None).expect("/proc/self");
        assert!(s.rss_mb > 1.0 && s.threads >= 1 && s.fds >= 1, "{s:?}");
        assert!(sample(Some(u32::MAX)).is_none());
        assert!(load_avg_1m().is_some_and(|l| l >= 0.0));
    }
}
