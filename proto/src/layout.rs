//! The payloads that cross process boundaries: fixed-size `#[repr(C)]` structs with no
//! pointers, so iceoryx2 can hand them over in shared memory and a C or Python
//! (`ctypes.Structure`) peer can declare the same layout.
//!
//! Every field is laid out without implicit padding (8-byte fields first or in pairs of
//! 4-byte fields), so the byte offsets are the sums of the sizes before them; the tests
//! check this against the table in `docs/env-server-protocol.md`. Booleans are `u32`
//! (0 or 1) and names are NUL-padded UTF-8, both of which ctypes maps directly.
//!
//! Numbers are `f64`: the simulator computes in `f64`, and the serial mode (no IPC) must
//! produce the same transitions bit for bit as a run over this protocol, which `f32` would
//! break by rounding. The north linac's largest payload is under 2.5 KB either way.

use iceoryx2::prelude::ZeroCopySend;

/// The protocol version this crate speaks. Every request and every published message carries
/// it; a server answers a request of another version with [`Status::VersionMismatch`].
/// Bump it whenever a layout or a meaning below changes (v2: `EnvRequest::client_node`,
/// the rate limit and energy interlock in `EnvSpecMsg`, [`Status::ActorInUse`]; v3:
/// [`RequestKind::Read`], resets measured and interlocked like steps, a protected simulator
/// starting at an in-band setting, [`Status::InterlockTripped`]).
pub const PROTOCOL_VERSION: u32 = 3;

/// Capacity of every state, observation and action array: the north linac (197 cavities)
/// with room to spare. A larger problem is refused when its spec is encoded.
pub const MAX_DIM: usize = 256;
/// Capacity of the observables array (CEBAF has 3: energy, heat, trip).
pub const MAX_OBSERVABLES: usize = 8;
/// Capacity of the reward array (one per objective; `vector` has 2).
pub const MAX_OBJECTIVES: usize = 4;
/// Bytes of a fixed name (problem, observable, objective), NUL-padded UTF-8; at most
/// `NAME_LEN - 1` bytes of text so a C reader always finds a terminating NUL.
pub const NAME_LEN: usize = 32;
/// Bytes of the human-readable message of a response (why it was refused).
pub const MESSAGE_LEN: usize = 256;
/// Slots of the per-status counters in [`EnvStatusMsg`]: one per status code.
pub const STATUS_SLOTS: usize = 16;

/// What a request asks for.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RequestKind {
    /// Start an episode from a random state (`seed` reseeds first when `has_seed == 1`).
    Reset = 1,
    /// Start an episode from the state in `values[..len]`.
    ResetTo = 2,
    /// Apply the action in `values[..len]`.
    Step = 3,
    /// Read the machine without moving it: the observation now (on a machine whose state is
    /// its setting, such as CEBAF, the setting in action units) and the observables measured
    /// there. Changes no episode and no counter of the protection.
    Read = 4,
}

impl RequestKind {
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(Self::Reset),
            2 => Some(Self::ResetTo),
            3 => Some(Self::Step),
            4 => Some(Self::Read),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Reset => "reset",
            Self::ResetTo => "reset_to",
            Self::Step => "step",
            Self::Read => "read",
        }
    }
}

/// The outcome of a request. Anything but `Ok` means nothing was applied to the machine.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Status {
    Ok = 0,
    /// The request's `protocol_version` is not the server's.
    VersionMismatch = 1,
    /// `len` is not the dimension the server expects (action, or state for `ResetTo`).
    WrongDimension = 2,
    /// An action component is NaN or ±∞.
    NonFiniteAction = 3,
    /// An action component lies outside `[action_low, action_high]` by more than the
    /// published tolerance.
    OutOfRangeAction = 4,
    /// An action component moves further from the machine's current setting than the
    /// published per-step change limit.
    ChangeLimited = 5,
    /// A step with no episode running: never reset, or the episode is over.
    NotReset = 6,
    /// A step whose `episode_id` is not the one of the actor's last reset.
    WrongEpisode = 7,
    /// A step whose `sequence` is not above the actor's previous request.
    OutOfOrder = 8,
    /// The watchdog returned this actor's machine to its last safe settings after a
    /// silence; the episode is void, reset to go on.
    WatchdogRestored = 9,
    /// `kind` is not a [`RequestKind`].
    UnknownRequest = 10,
    /// The server already keeps its maximum number of actors.
    TooManyActors = 11,
    /// A `ResetTo` state the machine cannot take (non-finite, out of its space).
    InvalidState = 12,
    /// The simulator or machine failed for another reason, or a step's measurement was not
    /// finite or tripped the energy interlock (then the last safe settings are restored);
    /// see the message.
    MachineFault = 13,
    /// Another client, whose node is still alive, already holds this actor id's machine.
    ActorInUse = 14,
    /// The move (a step or a reset) was applied and measured, and its constrained
    /// observable lay outside the band by more than the energy interlock's margin: the
    /// last safe settings are restored and the episode is over. Not a failure of the
    /// machine: the next move may go ahead at once.
    InterlockTripped = 15,
}

impl Status {
    pub const ALL: [Status; 16] = [
        Status::Ok,
        Status::VersionMismatch,
        Status::WrongDimension,
        Status::NonFiniteAction,
        Status::OutOfRangeAction,
        Status::ChangeLimited,
        Status::NotReset,
        Status::WrongEpisode,
        Status::OutOfOrder,
        Status::WatchdogRestored,
        Status::UnknownRequest,
        Status::TooManyActors,
        Status::InvalidState,
        Status::MachineFault,
        Status::ActorInUse,
        Status::InterlockTripped,
    ];

    pub fn code(self) -> u32 {
        self as u32
    }

    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.iter().copied().find(|s| s.code() == code)
    }

    /// The snake-case name used in logs, docs and the conformance checklist.
    pub fn name(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::VersionMismatch => "version_mismatch",
            Status::WrongDimension => "wrong_dimension",
            Status::NonFiniteAction => "non_finite_action",
            Status::OutOfRangeAction => "out_of_range_action",
            Status::ChangeLimited => "change_limited",
            Status::NotReset => "not_reset",
            Status::WrongEpisode => "wrong_episode",
            Status::OutOfOrder => "out_of_order",
            Status::WatchdogRestored => "watchdog_restored",
            Status::UnknownRequest => "unknown_request",
            Status::TooManyActors => "too_many_actors",
            Status::InvalidState => "invalid_state",
            Status::MachineFault => "machine_fault",
            Status::ActorInUse => "actor_in_use",
            Status::InterlockTripped => "interlock_tripped",
        }
    }
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The leading fields of every request and response. A response echoes the request's
/// `kind`, `actor_id`, `episode_id` and `sequence`, and carries the server's own
/// `protocol_version`, so both sides of a mismatch are visible.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("lcrl::Envelope")]
pub struct Envelope {
    pub protocol_version: u32,
    /// A [`RequestKind`] code.
    pub kind: u32,
    /// Chosen by the actor, unique within a run: the server keeps one machine per actor.
    pub actor_id: u64,
    /// Chosen by the actor at each reset; steps must carry the current one.
    pub episode_id: u64,
    /// Increases with every request of an actor; a step that does not is refused.
    pub sequence: u64,
}

/// A reset or step request (service `…/step`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("lcrl::EnvRequest")]
pub struct EnvRequest {
    pub envelope: Envelope,
    /// `Reset` only: the seed, used when `has_seed == 1`.
    pub seed: u64,
    pub has_seed: u32,
    /// Number of valid entries in `values`.
    pub len: u32,
    /// `Step`: the action; `ResetTo`: the state; unused otherwise.
    pub values: [f64; MAX_DIM],
    /// The sending client's iceoryx2 node id (low and high 64 bits; 0 when not given). An
    /// actor id's machine belongs to the client that first used it for as long as this node
    /// is alive; a client that gives no node id can have its machine taken over at any time.
    pub client_node: [u64; 2],
}

/// The answer to one [`EnvRequest`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("lcrl::EnvResponse")]
pub struct EnvResponse {
    pub envelope: Envelope,
    /// A [`Status`] code; the fields below are meaningful only for `Ok`.
    pub status: u32,
    /// 1 when the next state's value is zero (every CEBAF step).
    pub terminated: u32,
    /// 1 when the episode was cut by its time limit (Pendulum after 200 steps).
    pub truncated: u32,
    pub obs_len: u32,
    pub reward_len: u32,
    pub observables_len: u32,
    /// `C(o)` of this step's observables (≤ 0); 0 after a reset.
    pub constraint: f64,
    /// The next observation (after a step) or the first one (after a reset).
    pub obs: [f64; MAX_DIM],
    /// One reward per objective, without the constraint penalty.
    pub reward: [f64; MAX_OBJECTIVES],
    /// The step's observables (`[E, H, T]` for CEBAF).
    pub observables: [f64; MAX_OBSERVABLES],
    /// Why a request was refused (NUL-padded UTF-8), empty for `Ok`.
    pub message: [u8; MESSAGE_LEN],
}

/// What an env-server serves (service `…/spec`, published once with history so late
/// joiners get it).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("lcrl::EnvSpec")]
pub struct EnvSpecMsg {
    pub protocol_version: u32,
    pub obs_dim: u32,
    pub action_dim: u32,
    /// Length of a `ResetTo` state (CEBAF: the normalised gradients; Pendulum: `[θ, θ̇]`).
    pub state_dim: u32,
    pub observables_len: u32,
    pub objectives_len: u32,
    /// Steps per episode (1 for CEBAF, 200 for Pendulum).
    pub episode_len: u32,
    /// Index of the constrained observable.
    pub constraint_observable: u32,
    /// The constraint band `[lower, upper]` (±∞ for an open side) and its penalty slope.
    pub constraint_lower: f64,
    pub constraint_upper: f64,
    pub constraint_weight: f64,
    /// Hash of the physics parameters (cavity table) the server steps.
    pub table_hash: u64,
    /// Changes whenever the server (re)starts: a client sees a restart here.
    pub server_instance: u64,
    /// Out-of-range tolerance: actions within it of a bound are clamped, beyond refused.
    pub action_tolerance: f64,
    /// Per-step change limit in action units; +∞ when off.
    pub max_step_change: f64,
    /// Watchdog silence in milliseconds; 0 when off.
    pub watchdog_ms: u64,
    pub problem: [u8; NAME_LEN],
    /// The objective the server was started with (`heat`, `trip`, `multi`, `vector`, `reward`).
    pub objective: [u8; NAME_LEN],
    pub observable_names: [[u8; NAME_LEN]; MAX_OBSERVABLES],
    pub objective_names: [[u8; NAME_LEN]; MAX_OBJECTIVES],
    pub action_low: [f64; MAX_DIM],
    pub action_high: [f64; MAX_DIM],
    /// Rate limit: largest change of one action component per second since the setting
    /// before it was applied, in action units; +∞ when off.
    pub max_change_per_s: f64,
    /// Energy interlock: a step whose constrained observable lies further than this outside
    /// the band is a fault (the last safe settings are restored); +∞ when off.
    pub energy_interlock_margin: f64,
}

/// Counters of an env-server (service `…/status`, published with history every second and
/// whenever a counter changes).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("lcrl::EnvStatus")]
pub struct EnvStatusMsg {
    pub protocol_version: u32,
    /// Actors the server keeps a machine for.
    pub actors: u32,
    pub server_instance: u64,
    pub uptime_ms: u64,
    pub resets_served: u64,
    pub steps_served: u64,
    pub watchdog_restores: u64,
    /// `responses[code]`: how many responses carried status `code` (`responses[0]` counts
    /// the accepted ones; every other slot is a refusal of that kind).
    pub responses: [u64; STATUS_SLOTS],
}

impl Envelope {
    pub fn request(kind: RequestKind, actor_id: u64, episode_id: u64, sequence: u64) -> Self {
        Self {
            protocol_version: PROTOCOL_VERSION,
            kind: kind as u32,
            actor_id,
            episode_id,
            sequence,
        }
    }
}

impl EnvRequest {
    /// A request with no values.
    pub fn new(envelope: Envelope) -> Self {
        Self {
            envelope,
            seed: 0,
            has_seed: 0,
            len: 0,
            values: [0.0; MAX_DIM],
            client_node: [0; 2],
        }
    }

    /// A request carrying `values` (action or state); refuses more than [`MAX_DIM`].
    pub fn with_values(envelope: Envelope, values: &[f64]) -> Result<Self, crate::ProtoError> {
        let mut request = Self::new(envelope);
        if values.len() > MAX_DIM {
            return Err(crate::ProtoError::TooLarge {
                what: "request values",
                got: values.len(),
                max: MAX_DIM,
            });
        }
        request.values[..values.len()].copy_from_slice(values);
        request.len = values.len() as u32;
        Ok(request)
    }

    /// The valid values, or `None` when `len` exceeds the capacity (a malformed request).
    pub fn values(&self) -> Option<&[f64]> {
        self.values.get(..self.len as usize)
    }
}

impl EnvResponse {
    /// An answer to `request` with `status` and nothing else filled in.
    pub fn answer(request: &Envelope, status: Status) -> Self {
        Self {
            envelope: Envelope {
                protocol_version: PROTOCOL_VERSION,
                ..*request
            },
            status: status.code(),
            terminated: 0,
            truncated: 0,
            obs_len: 0,
            reward_len: 0,
            observables_len: 0,
            constraint: 0.0,
            obs: [0.0; MAX_DIM],
            reward: [0.0; MAX_OBJECTIVES],
            observables: [0.0; MAX_OBSERVABLES],
            message: [0; MESSAGE_LEN],
        }
    }

    /// A refusal of `request` with a message (cut at a character boundary to fit).
    pub fn refusal(request: &Envelope, status: Status, message: &str) -> Self {
        let mut response = Self::answer(request, status);
        write_text(&mut response.message, message);
        response
    }
}

/// Write `text` NUL-padded into `dst`, cut at a character boundary so that at least one NUL
/// remains. For messages, where cutting is harmless; names use [`crate::spec::encode_name`].
pub fn write_text(dst: &mut [u8], text: &str) {
    dst.fill(0);
    let mut end = text.len().min(dst.len().saturating_sub(1));
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    dst[..end].copy_from_slice(&text.as_bytes()[..end]);
}

/// The text before the first NUL; invalid UTF-8 is replaced rather than refused, since this
/// is for display.
pub fn read_text(src: &[u8]) -> String {
    let mut text = String::new();
    read_text_into(src, &mut text);
    text
}

/// [`read_text`] into `out` (cleared first), reusing its capacity: no allocation for valid
/// UTF-8 that fits.
pub fn read_text_into(src: &[u8], out: &mut String) {
    let end = src.iter().position(|&b| b == 0).unwrap_or(src.len());
    out.clear();
    out.push_str(&String::from_utf8_lossy(&src[..end]));
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, offset_of, size_of};
    use iceoryx2::prelude::ZeroCopySend;

    // Offsets written out from the field sizes (the table in docs/env-server-protocol.md),
    // not read back from the compiler: a reordering or a padding hole makes these fail.
    #[test]
    fn layouts_have_the_documented_offsets_and_no_padding() {
        assert_eq!(size_of::<Envelope>(), 32);
        assert_eq!(offset_of!(Envelope, kind), 4);
        assert_eq!(offset_of!(Envelope, actor_id), 8);
        assert_eq!(offset_of!(Envelope, episode_id), 16);
        assert_eq!(offset_of!(Envelope, sequence), 24);

        assert_eq!(offset_of!(EnvRequest, seed), 32);
        assert_eq!(offset_of!(EnvRequest, has_seed), 40);
        assert_eq!(offset_of!(EnvRequest, len), 44);
        assert_eq!(offset_of!(EnvRequest, values), 48);
        assert_eq!(offset_of!(EnvRequest, client_node), 48 + 8 * MAX_DIM);
        assert_eq!(size_of::<EnvRequest>(), 64 + 8 * MAX_DIM);

        assert_eq!(offset_of!(EnvResponse, status), 32);
        assert_eq!(offset_of!(EnvResponse, observables_len), 52);
        assert_eq!(offset_of!(EnvResponse, constraint), 56);
        assert_eq!(offset_of!(EnvResponse, obs), 64);
        assert_eq!(offset_of!(EnvResponse, reward), 64 + 8 * MAX_DIM);
        assert_eq!(
            offset_of!(EnvResponse, observables),
            64 + 8 * (MAX_DIM + MAX_OBJECTIVES)
        );
        let message = 64 + 8 * (MAX_DIM + MAX_OBJECTIVES + MAX_OBSERVABLES);
        assert_eq!(offset_of!(EnvResponse, message), message);
        assert_eq!(size_of::<EnvResponse>(), message + MESSAGE_LEN);

        assert_eq!(offset_of!(EnvSpecMsg, constraint_lower), 32);
        assert_eq!(offset_of!(EnvSpecMsg, watchdog_ms), 88);
        assert_eq!(offset_of!(EnvSpecMsg, problem), 96);
        assert_eq!(offset_of!(EnvSpecMsg, objective), 96 + NAME_LEN);
        assert_eq!(offset_of!(EnvSpecMsg, observable_names), 96 + 2 * NAME_LEN);
        let low = 96 + NAME_LEN * (2 + MAX_OBSERVABLES + MAX_OBJECTIVES);
        assert_eq!(offset_of!(EnvSpecMsg, action_low), low);
        assert_eq!(offset_of!(EnvSpecMsg, action_high), low + 8 * MAX_DIM);
        assert_eq!(offset_of!(EnvSpecMsg, max_change_per_s), low + 16 * MAX_DIM);
        assert_eq!(
            offset_of!(EnvSpecMsg, energy_interlock_margin),
            low + 16 * MAX_DIM + 8
        );
        assert_eq!(size_of::<EnvSpecMsg>(), low + 16 * MAX_DIM + 16);

        assert_eq!(offset_of!(EnvStatusMsg, responses), 48);
        assert_eq!(size_of::<EnvStatusMsg>(), 48 + 8 * STATUS_SLOTS);

        for align in [
            align_of::<EnvRequest>(),
            align_of::<EnvResponse>(),
            align_of::<EnvSpecMsg>(),
            align_of::<EnvStatusMsg>(),
        ] {
            assert_eq!(align, 8);
        }
    }

    #[test]
    fn type_names_are_the_stable_ones_peers_declare() {
        // SAFETY: `type_name` is unsafe only because a wrong name would let mismatched types
        // share a service; reading it is harmless.
        let names = unsafe {
            [
                EnvRequest::type_name(),
                EnvResponse::type_name(),
                EnvSpecMsg::type_name(),
                EnvStatusMsg::type_name(),
            ]
        };
        assert_eq!(
            names,
            [
                "lcrl::EnvRequest",
                "lcrl::EnvResponse",
                "lcrl::EnvSpec",
                "lcrl::EnvStatus"
            ]
        );
    }

    #[test]
    fn status_and_kind_codes_round_trip_and_fit_the_counters() {
        for s in Status::ALL {
            assert_eq!(Status::from_code(s.code()), Some(s));
            assert!((s.code() as usize) < STATUS_SLOTS);
        }
        let mut names: Vec<_> = Status::ALL.iter().map(|s| s.name()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), Status::ALL.len());
        assert_eq!(Status::from_code(99), None);
        for k in [
            RequestKind::Reset,
            RequestKind::ResetTo,
            RequestKind::Step,
            RequestKind::Read,
        ] {
            assert_eq!(RequestKind::from_code(k as u32), Some(k));
        }
        assert_eq!(RequestKind::from_code(0), None);
    }

    #[test]
    fn text_is_cut_at_a_character_boundary_and_keeps_a_nul() {
        let mut buf = [0xffu8; 8];
        write_text(&mut buf, "aéééé"); // 1 + 4·2 bytes: only "aééé" (7 bytes) fits with the NUL
        assert_eq!(read_text(&buf), "aééé");
        assert_eq!(buf[7], 0);
        let mut buf = [0xffu8; 5];
        write_text(&mut buf, "aééé"); // 4 bytes fit, but byte 4 is mid-character
        assert_eq!(read_text(&buf), "aé");
        assert_eq!(read_text(b"abc"), "abc");
    }

    #[test]
    fn request_values_refuse_more_than_the_capacity() {
        let env = Envelope::request(RequestKind::Step, 1, 2, 3);
        let r = EnvRequest::with_values(env, &[1.0, 2.0]).unwrap();
        assert_eq!(r.values(), Some(&[1.0, 2.0][..]));
        assert!(EnvRequest::with_values(env, &vec![0.0; MAX_DIM + 1]).is_err());
        let mut bad = r;
        bad.len = MAX_DIM as u32 + 1;
        assert_eq!(bad.values(), None);
    }
}
