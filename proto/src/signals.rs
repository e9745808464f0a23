//! Ctrl-C and SIGTERM for every lcrl process, without losing one.
//!
//! iceoryx2 catches signals into a single "last signal" slot that some of its own calls
//! clear (shared-memory creation resets it to detect a failing `memset`), and we saw a
//! SIGTERM lost that way: the process served on until a second one. So an lcrl process lets
//! iceoryx2 install its signal capture first, then takes SIGINT and SIGTERM over with a
//! handler that only sets a flag no iceoryx2 call touches; the process's loop reads the
//! flag. The first signal asks for a clean shutdown; a second one exits at once (status 130),
//! for a process stuck in its cleanup.
//!
//! (Blocking the signals and taking them with `sigwait` in a thread of their own would also
//! work, but a blocked signal mask made iceoryx2's round trips several times slower here.)

use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::time::Duration;

use iceoryx2::prelude::{CallbackProgression, WaitSetBuilder, ipc};

use crate::ProtoError;

static REQUESTED: AtomicBool = AtomicBool::new(false);
static SIGNALS: AtomicU32 = AtomicU32::new(0);
static INSTALLED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_termination_signal(_signal: libc::c_int) {
    // Only async-signal-safe operations here: atomics and _exit.
    if SIGNALS.fetch_add(1, Ordering::SeqCst) >= 1 {
        // SAFETY: _exit is async-signal-safe; the process ends without running destructors.
        unsafe { libc::_exit(130) };
    }
    REQUESTED.store(true, Ordering::SeqCst);
}

/// The process's termination request.
#[derive(Debug, Clone, Copy)]
pub struct Termination {
    flag: &'static AtomicBool,
}

impl Termination {
    /// Take over SIGINT and SIGTERM for this process. Call it once at the start of `main`;
    /// calling it again returns the same flag.
    pub fn install() -> Result<Self, ProtoError> {
        if INSTALLED.swap(true, Ordering::SeqCst) {
            return Ok(Self { flag: &REQUESTED });
        }
        // iceoryx2 installs its signal capture lazily, the first time it looks for a
        // signal; make that happen now, or it would later replace our handler. A wait set
        // with signal handling looks before it waits; the interval gives it something to
        // wait on, and a zero timeout makes the wait return at once.
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| ProtoError::Signals {
                reason: format!("creating a wait set: {e:?}"),
            })?;
        let _tick = waitset
            .attach_interval(Duration::from_secs(3600))
            .map_err(|e| ProtoError::Signals {
                reason: format!("attaching an interval: {e:?}"),
            })?;
        let _ = waitset
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, Duration::ZERO);

        for signal in [libc::SIGINT, libc::SIGTERM] {
            // SAFETY: a zeroed sigaction with our handler and an empty mask is a valid
            // action; the handler only touches atomics (and calls _exit).
            let rc = unsafe {
                let mut action: libc::sigaction = std::mem::zeroed();
                action.sa_sigaction = on_termination_signal as *const () as libc::sighandler_t;
                libc::sigemptyset(&mut action.sa_mask);
                action.sa_flags = libc::SA_RESTART;
                libc::sigaction(signal, &action, std::ptr::null_mut())
            };
            if rc != 0 {
                return Err(ProtoError::Signals {
                    reason: format!("sigaction({signal}) failed"),
                });
            }
        }
        Ok(Self { flag: &REQUESTED })
    }

    /// Whether SIGINT or SIGTERM has arrived.
    pub fn requested(&self) -> bool {
        self.flag.load(Ordering::SeqCst)
    }

    /// The flag itself, for code that takes an `&AtomicBool`.
    pub fn flag(&self) -> &'static AtomicBool {
        self.flag
    }
}

// Tested through processes (a signal sent to a multi-threaded test harness could reach a
// thread before this is installed): env-server/tests/serve_ipc.rs sends SIGTERM and SIGINT
// to `env-server serve`, and conformance_cli.rs SIGTERM to the example server, and check the
// clean exit.
