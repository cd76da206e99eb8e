//! Thread priorities: the bulk lane's workers and the shadow evaluation run at the lowest OS
//! priority, so that they take only what the interactive lane leaves.

/// Lowers the calling thread's scheduling priority to the least (the bulk lane's workers).
#[allow(unsafe_code, reason = "setpriority is libc's; it takes no pointers")]
pub(super) fn lowest_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: setpriority reads its three integer arguments only; `gettid` names this thread.
    unsafe {
        let tid = libc::gettid();
        libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, 19);
    }
}
