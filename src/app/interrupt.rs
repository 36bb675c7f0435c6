//! Interrupted commands leave no half-written file. [`install`] blocks SIGINT and SIGTERM in the
//! calling thread (so in every thread it spawns later, which inherit the mask) and starts one
//! thread that waits for them with `sigwait`; on a signal it removes the temporary files of the
//! writes in flight ([`crate::io::remove_partial_files`], which keeps new writes and renames
//! from happening) and exits with `128 + signal`, as a shell reports a killed command. Outputs
//! are written to a temporary name and renamed (`io::write_atomic`), so every file under
//! its final name is complete. SIGKILL cannot be caught: it can leave a `.NAME.partial-PID`
//! file, never a partial file under the final name.

/// Installs the handling; call it first thing in `main`, before any thread exists. Does nothing
/// (and returns false) where signals are not available or the mask cannot be set.
#[cfg(unix)]
pub fn install() -> bool {
    // SAFETY: `sigset_t` is plain data that sigemptyset initialises; pthread_sigmask changes the
    // calling thread's mask only; both are called with valid pointers.
    let set = unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGINT);
        libc::sigaddset(&mut set, libc::SIGTERM);
        if libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) != 0 {
            return false;
        }
        set
    };
    let spawned = std::thread::Builder::new().name("d3fields-signals".into()).spawn(move || loop {
        let mut signal: libc::c_int = 0;
        // SAFETY: `set` is an initialised signal set and `signal` a valid out pointer.
        if unsafe { libc::sigwait(&set, &mut signal) } == 0 {
            let _held = crate::io::remove_partial_files();
            std::process::exit(128 + signal);
        }
    });
    spawned.is_ok()
}

/// Installs the handling; call it first thing in `main`. Without Unix signals, nothing to do.
#[cfg(not(unix))]
pub fn install() -> bool {
    false
}
