//! The lcrl wire protocol: the one definition of every message layout, service name,
//! status code and protocol version shared by lcrl's processes (env-server, actors,
//! learner) and by any machine a lab puts behind the same protocol.
//!
//! Within lcrl it depends on `lcrl-nn` alone (for the policy header's layout encoding);
//! the env-server, the actor and the learner depend on it.
//!
//! # The env-server protocol in brief
//!
//! `docs/env-server-protocol.md` is the full description; in short, an env-server for
//! problem `P` in run `R` offers, with the iceoryx2 config of [`RunId::iceoryx_config`]:
//!
//! | service | pattern | payload |
//! |---|---|---|
//! | `lcrl/R/env/P/step` | request-response | [`EnvRequest`] → [`EnvResponse`] |
//! | `lcrl/R/env/P/spec` | publish-subscribe, history 1 | [`EnvSpecMsg`] |
//! | `lcrl/R/env/P/status` | publish-subscribe, history 1 | [`EnvStatusMsg`] |
//! | `lcrl/R/env/P/request-ready` | event | clients → server |
//! | `lcrl/R/env/P/response-ready` | event | server → clients |
//!
//! A client reads the spec, checks its [`PROTOCOL_VERSION`] and dimensions, then sends
//! `Reset`/`ResetTo`/`Step` requests; each carries the protocol version, the actor id, the
//! episode id and a sequence number, and each response echoes them with a [`Status`].
//! Anything but [`Status::Ok`] means nothing was applied to the machine.
//!
//! Capacities are fixed: [`MAX_DIM`] = 256 values per state or action (the north linac has
//! 197), [`MAX_OBSERVABLES`], [`MAX_OBJECTIVES`], names of [`NAME_LEN`] bytes. A larger
//! problem is refused when its spec is encoded ([`ProtoError::ProblemTooLarge`]).
//!
//! Payload type names are explicit and stable (`lcrl::EnvRequest`, `lcrl::EnvResponse`,
//! `lcrl::EnvSpec`, `lcrl::EnvStatus`): iceoryx2 matches services across languages by type
//! name, size and alignment, so a Python `ctypes.Structure` with these names and the
//! documented layout talks to a Rust server.
//!
//! Every lcrl process calls [`restrict_new_files_to_owner`] and [`Termination::install`] at
//! the start of `main` (files it writes are its user's alone; SIGINT/SIGTERM set a flag its
//! loop reads), creates its nodes with [`RunId::create_node`] (the run's iceoryx2 files are
//! its user's alone) and, after dropping its iceoryx2 nodes, [`RunId::release`] (the last
//! process of a run removes the run's shared memory). Run ids have at most 16 characters
//! ([`run::RUN_ID_MAX_LEN`]).
//!
//! iceoryx2 is used only through this crate (re-exported as [`iceoryx2`]) so the whole
//! workspace shares one build of it with its log routed to `tracing`.

pub mod client;
pub mod layout;
pub mod ramp;
pub mod register;
pub mod run;
pub mod runtime;
pub mod seed;
pub mod signals;
pub mod spec;
pub mod wake;

pub use iceoryx2;

pub use client::{EnvClient, Reply};
pub use layout::{
    EnvRequest, EnvResponse, EnvSpecMsg, EnvStatusMsg, Envelope, MAX_DIM, MAX_OBJECTIVES,
    MAX_OBSERVABLES, MESSAGE_LEN, NAME_LEN, PROTOCOL_VERSION, RequestKind, STATUS_SLOTS, Status,
};
pub use run::{EnvServiceNames, NodeCount, RunId, restrict_new_files_to_owner};
pub use signals::Termination;
pub use spec::{Band, ModelSpec, ProtectionInfo, SpecInfo, StatusInfo};

use std::time::Duration;

/// Errors of encoding, decoding and naming.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtoError {
    #[error("{what} {value:?} {reason}")]
    BadToken {
        what: &'static str,
        value: String,
        reason: String,
    },
    #[error(
        "problem {problem} has {what} = {got}, more than the lcrl protocol carries (MAX_DIM = {max}); \
         raise MAX_DIM in lcrl-proto and bump PROTOCOL_VERSION"
    )]
    ProblemTooLarge {
        problem: String,
        what: &'static str,
        got: usize,
        max: usize,
    },
    #[error("{what}: {got} values, at most {max} fit")]
    TooLarge {
        what: &'static str,
        got: usize,
        max: usize,
    },
    #[error("{what} {name:?} does not fit a name field (at most {max} bytes, no NUL)")]
    BadName {
        what: &'static str,
        name: String,
        max: usize,
    },
    #[error("{what} is not valid UTF-8")]
    NotUtf8 { what: &'static str },
    #[error("inconsistent spec: {reason}")]
    Inconsistent { reason: String },
    #[error("unknown status code {0}")]
    UnknownStatus(u32),
    #[error("iceoryx2 configuration: {reason}")]
    Config { reason: String },
    #[error("signal handling: {reason}")]
    Signals { reason: String },
    #[error("iceoryx2 failed creating a node of run {run}: {reason}")]
    Node { run: String, reason: String },
    #[error(
        "{path} {reason}; a run's files must be its user's alone (another user could read \
         them or block the run)"
    )]
    NotOwnerOnly { path: String, reason: String },
    #[error("spec mismatch between {self_side} and {other_side}:{differences}")]
    SpecMismatch {
        self_side: String,
        other_side: String,
        differences: String,
    },
}

/// Errors of an [`EnvClient`].
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error(transparent)]
    Proto(#[from] ProtoError),
    #[error("iceoryx2 failed {during}: {reason}")]
    Ipc { during: String, reason: String },
    #[error(
        "no env-server for problem {problem} in run {run}: no spec published within {waited:?}"
    )]
    NoServer {
        problem: String,
        run: String,
        waited: Duration,
    },
    #[error(
        "protocol version mismatch: env-server {problem} speaks lcrl protocol v{server}, this client v{client}"
    )]
    VersionMismatch {
        problem: String,
        server: u32,
        client: u32,
    },
    #[error("env-server {problem} did not answer {what} within {waited:?}")]
    Timeout {
        problem: String,
        what: &'static str,
        waited: Duration,
    },
    #[error("env-server {problem} is gone: {what} reached no server")]
    Disconnected { problem: String, what: &'static str },
    #[error("env-server {problem} refused {what}: {status}: {message}")]
    Refused {
        problem: String,
        what: &'static str,
        status: Status,
        message: String,
    },
    #[error("env-server {problem} broke the protocol: {reason}")]
    Protocol { problem: String, reason: String },
}
