//! Resident memory, thread and descriptor counts and CPU time of a process, and the load
//! average, from `/proc` (Linux). `None` where the process is gone or the file does not parse.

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
    let dir = pid.map_or_else(|| "/proc/self".to_string(), |p| format!("/proc/{p}"));
    let status = std::fs::read_to_string(format!("{dir}/status")).ok()?;
    let field = |name: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
    };
    let stat = std::fs::read_to_string(format!("{dir}/stat")).ok()?;
    Some(ProcSample {
        rss_mb: field("VmRSS:")? as f64 / 1024.0,
        threads: field("Threads:")?,
        fds: std::fs::read_dir(format!("{dir}/fd")).map_or(0, |d| d.count() as u64),
        cpu_s: cpu_seconds(&stat)?,
    })
}

/// Resident memory of this process in MiB (0 when unreadable).
pub fn rss_mb() -> f64 {
    sample(None).map_or(0.0, |s| s.rss_mb)
}

/// utime + stime of a `/proc/<pid>/stat` line. The command name (field 2) may hold spaces
/// and parentheses, so fields are counted after its closing parenthesis.
fn cpu_seconds(stat: &str) -> Option<f64> {
    let rest = &stat[stat.rfind(')')? + 1..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // Fields 14 and 15 of the line are the 12th and 13th after the name.
    let ticks = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    Some(ticks as f64 / if hz > 0 { hz as f64 } else { 100.0 })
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
    }

    #[test]
    fn cpu_time_skips_the_command_name() {
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
        let line = "42 (a) b (c)) S 1 2 3 4 5 6 7 8 9 10 250 50 0 0 20 0 1 0";
        assert_eq!(cpu_seconds(line), Some(300.0 / hz));
        assert_eq!(cpu_seconds("garbage"), None);
    }
}
