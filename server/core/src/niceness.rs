//! Thread priority for background work (shadow inference).

/// Niceness of background threads: under contention, CFS gives a nice-10 thread about a tenth of
/// the CPU a nice-0 thread gets; alone on a core it runs at full speed.
pub const BACKGROUND_NICE: i32 = 10;

/// Lowers the calling thread's scheduling priority to [`BACKGROUND_NICE`] (Linux: niceness is
/// per thread). Elsewhere a no-op.
#[cfg(target_os = "linux")]
#[allow(unsafe_code)]
pub fn lower_current_thread() -> std::io::Result<()> {
    // SAFETY: gettid and setpriority take and return plain integers and touch no memory of ours;
    // PRIO_PROCESS with a thread id addresses that one thread on Linux.
    let r = unsafe {
        let tid = libc::gettid();
        libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, BACKGROUND_NICE)
    };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

#[cfg(not(target_os = "linux"))]
pub fn lower_current_thread() -> std::io::Result<()> {
    Ok(())
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    #[test]
    fn a_background_thread_runs_at_nice_10() {
        let nice = std::thread::spawn(|| {
            super::lower_current_thread().expect("raising niceness needs no privilege");
            let stat = std::fs::read_to_string("/proc/thread-self/stat").expect("procfs");
            let rest = stat.rsplit_once(')').expect("stat format").1.to_string();
            // Field 19 of stat (niceness) is the 17th after the command name.
            rest.split_whitespace()
                .nth(16)
                .expect("niceness")
                .parse::<i32>()
                .expect("number")
        })
        .join()
        .expect("thread");
        assert_eq!(nice, super::BACKGROUND_NICE);
        // The calling thread is untouched.
        let stat = std::fs::read_to_string("/proc/thread-self/stat").expect("procfs");
        let rest = stat.rsplit_once(')').expect("stat format").1.to_string();
        let mine: i32 = rest
            .split_whitespace()
            .nth(16)
            .expect("niceness")
            .parse()
            .expect("number");
        assert_ne!(mine, super::BACKGROUND_NICE);
    }
}
