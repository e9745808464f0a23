//! Every decoder of another process's bytes, on any bytes: no panic, and what is accepted
//! stays within the capacities. Each decoder is fed arbitrary bytes of its message's size,
//! and valid messages with a few bytes and 32-bit fields overwritten (lengths around the
//! capacities, status and kind codes), which reach past the first check.
//!
//! A new decoder is one more entry in the `decoders!` table at the bottom.

use std::mem::size_of;
use std::time::Duration;

use lcrl_proto::register::{RegisterError, RegisterRequest, RegisterResponse, RegisterStatus};
use lcrl_proto::runtime::{RUNTIME_VERSION, RunSettings, TransitionMsg, TransitionView};
use lcrl_proto::{
    Band, EnvRequest, EnvResponse, EnvSpecMsg, EnvStatusMsg, Envelope, MAX_DIM, MAX_OBJECTIVES,
    MAX_OBSERVABLES, PROTOCOL_VERSION, ProtectionInfo, Reply, RequestKind, SpecInfo, Status,
    StatusInfo,
};
use proptest::prelude::*;

/// Cases per strategy and decoder: a few seconds for the whole file in CI.
const CASES: u32 = 2048;

/// The wire messages: `#[repr(C)]` structs of integers, floats and byte arrays only, so
/// every bit pattern of their size is a value, which is what a peer can put in shared memory.
trait Wire: Copy {}
impl Wire for EnvRequest {}
impl Wire for EnvResponse {}
impl Wire for EnvSpecMsg {}
impl Wire for EnvStatusMsg {}
impl Wire for TransitionMsg {}
impl Wire for RegisterResponse {}

fn from_bytes<T: Wire>(bytes: &[u8]) -> T {
    assert_eq!(bytes.len(), size_of::<T>());
    // SAFETY: `T: Wire` has no invalid bit patterns (see `Wire`), and `bytes` has its size;
    // read_unaligned needs no alignment.
    unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<T>()) }
}

fn to_bytes<T: Wire>(msg: &T) -> Vec<u8> {
    // SAFETY: `T: Wire` is plain data without padding (the layout tests check it), so all
    // of its bytes are initialised.
    unsafe { std::slice::from_raw_parts((msg as *const T).cast::<u8>(), size_of::<T>()) }.to_vec()
}

/// What a mutation writes over a 32-bit field: values around every capacity and code.
fn interesting_u32() -> impl Strategy<Value = u32> {
    let edges = [
        0,
        1,
        MAX_OBJECTIVES as u32,
        MAX_OBJECTIVES as u32 + 1,
        MAX_OBSERVABLES as u32,
        MAX_OBSERVABLES as u32 + 1,
        MAX_DIM as u32,
        MAX_DIM as u32 + 1,
        u32::MAX,
        0x7fc0_0000, // an f32 NaN
        0x7f80_0000, // f32 +∞
    ];
    prop_oneof![proptest::sample::select(edges.to_vec()), any::<u32>()]
}

/// A valid message's bytes with up to 8 bytes and up to 4 aligned 32-bit fields replaced.
fn mutated(valid: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let len = valid.len();
    (
        proptest::collection::vec((0..len, any::<u8>()), 0..8),
        proptest::collection::vec((0..len / 4, interesting_u32()), 0..4),
    )
        .prop_map(move |(bytes, words)| {
            let mut out = valid.clone();
            for (at, value) in bytes {
                out[at] = value;
            }
            for (word, value) in words {
                out[4 * word..4 * word + 4].copy_from_slice(&value.to_ne_bytes());
            }
            out
        })
}

fn valid_spec() -> EnvSpecMsg {
    let n = 8;
    SpecInfo {
        protocol_version: PROTOCOL_VERSION,
        problem: "8d".into(),
        objective: "heat".into(),
        obs_dim: n,
        action_dim: n,
        state_dim: n,
        observable_names: vec!["energy".into(), "heat".into(), "trip".into()],
        objective_names: vec!["heat".into()],
        action_low: vec![-1.0; n],
        action_high: vec![1.0; n],
        episode_len: 1,
        constraint: Band {
            observable: 0,
            lower: 1048.0,
            upper: 1052.0,
            weight: 5.0,
        },
        table_hash: 0x1234,
        server_instance: 7,
        protection: ProtectionInfo {
            action_tolerance: 1e-9,
            max_step_change: Some(0.1),
            watchdog: Some(Duration::from_millis(250)),
            max_change_per_s: Some(2.0),
            energy_interlock_margin: Some(0.5),
        },
    }
    .encode()
    .expect("a valid spec")
}

fn valid_status() -> EnvStatusMsg {
    let mut s = StatusInfo {
        actors: 2,
        steps_served: 10,
        ..StatusInfo::default()
    };
    s.responses[Status::ChangeLimited.code() as usize] = 3;
    s.encode()
}

fn valid_response() -> EnvResponse {
    let request = Envelope::request(RequestKind::Step, 1, 2, 3);
    let mut r = EnvResponse::refusal(&request, Status::Ok, "");
    r.obs_len = 8;
    r.reward_len = 1;
    r.observables_len = 3;
    r
}

fn valid_request() -> EnvRequest {
    let envelope = Envelope::request(RequestKind::Step, 1, 2, 3);
    EnvRequest::with_values(envelope, &[0.5; 8]).expect("8 values fit")
}

fn valid_transition() -> TransitionMsg {
    let mut t = TransitionMsg::zeroed();
    let view = TransitionView {
        obs: &[0.1; 8],
        action: &[0.2; 8],
        reward: &[-1.0],
        next_obs: &[0.3; 8],
        done: 1.0,
        observables: &[1050.0, 20.0, 0.0],
        alpha: &[],
    };
    t.fill(0, 1, &view).expect("a valid transition");
    t
}

// What each decoder promises for what it accepts (a panic anywhere fails the property);
// each returns whether the message was accepted.

fn check_spec(msg: &EnvSpecMsg) -> bool {
    let Ok(s) = SpecInfo::decode(msg) else {
        return false;
    };
    assert!(s.obs_dim <= MAX_DIM && s.action_dim <= MAX_DIM && s.state_dim <= MAX_DIM);
    assert_eq!(
        (s.action_low.len(), s.action_high.len()),
        (s.action_dim, s.action_dim)
    );
    assert!(s.observable_names.len() <= MAX_OBSERVABLES);
    assert!(s.objective_names.len() <= MAX_OBJECTIVES);
    true
}

fn check_status(msg: &EnvStatusMsg) -> bool {
    // Infallible, and nothing is lost: the learner and the conformance kit read counters.
    assert_eq!(StatusInfo::decode(msg).encode(), *msg);
    true
}

fn check_response(msg: &EnvResponse) -> bool {
    // Decoding into a reused reply (as the client does) gives what a fresh decode gives,
    // and a refusal leaves the reused reply as it was. Compared as text: NaN ≠ NaN.
    let mut reused = Reply::decode(&valid_response()).expect("the valid response");
    let before = format!("{reused:?}");
    let into = reused.decode_into(msg);
    match Reply::decode(msg) {
        Ok(r) => {
            assert!(into.is_ok());
            assert_eq!(format!("{reused:?}"), format!("{r:?}"));
            assert_eq!(r.status.code(), msg.status);
            assert_eq!(r.obs.len(), msg.obs_len as usize);
            assert!(r.obs.len() <= MAX_DIM);
            assert!(r.reward.len() <= MAX_OBJECTIVES);
            assert!(r.observables.len() <= MAX_OBSERVABLES);
            true
        }
        Err(e) => {
            assert_eq!(into.map_err(|e| e.to_string()), Err(e.to_string()));
            assert_eq!(format!("{reused:?}"), before);
            assert!(
                Status::from_code(msg.status).is_none()
                    || msg.obs_len as usize > MAX_DIM
                    || msg.reward_len as usize > MAX_OBJECTIVES
                    || msg.observables_len as usize > MAX_OBSERVABLES
            );
            false
        }
    }
}

fn check_request(msg: &EnvRequest) -> bool {
    let values = msg.values().map(<[f64]>::len);
    assert_eq!(
        values,
        (msg.len as usize <= MAX_DIM).then_some(msg.len as usize)
    );
    let kind = RequestKind::from_code(msg.envelope.kind);
    if let Some(kind) = kind {
        assert_eq!(kind as u32, msg.envelope.kind);
    }
    values.is_some() && kind.is_some()
}

fn check_transition(msg: &TransitionMsg) -> bool {
    let Ok(v) = msg.view() else {
        return false;
    };
    assert_eq!(v.obs.len(), msg.obs_len as usize);
    assert_eq!(v.next_obs.len(), v.obs.len());
    assert_eq!(v.action.len(), msg.action_len as usize);
    assert!(v.obs.len() <= MAX_DIM && v.action.len() <= MAX_DIM);
    assert!(v.reward.len() <= MAX_OBJECTIVES && v.alpha.len() <= MAX_OBJECTIVES);
    assert!(v.observables.len() <= MAX_OBSERVABLES);
    true
}

fn valid_registration_answer() -> RegisterResponse {
    let request = RegisterRequest {
        protocol_version: RUNTIME_VERSION,
        _pad: 0,
        actor_id: 3,
        incarnation: 0x5eed,
        pid: 4242,
    };
    let settings = RunSettings {
        actor_seed: 1,
        env_seed: 2,
        warmup: 500,
        decay_every: 1000,
        sigma: 0.1,
        decay: 0.95,
        preferences: 2,
        decades: 0.0,
    };
    RegisterResponse::answer(&request, Ok(0x7015_ce11), settings)
}

/// The actor reads the answer addressed to itself; a token only from an `Ok` of its version.
fn check_registration_answer(msg: &RegisterResponse) -> bool {
    match msg.outcome("fuzz", msg.actor_id, msg.incarnation) {
        Ok(registration) => {
            assert_eq!(msg.status, RegisterStatus::Ok as u32);
            assert_eq!(msg.protocol_version, RUNTIME_VERSION);
            assert_eq!(registration.token, msg.token);
            let s = registration.settings;
            assert!(s.sigma.is_finite() && s.sigma >= 0.0 && s.decay.is_finite());
            assert!(s.decades.is_finite() && s.decades >= 0.0);
            true
        }
        Err(RegisterError::Refused { status, .. }) => {
            assert_eq!(status as u32, msg.status);
            assert_ne!(msg.status, RegisterStatus::Ok as u32);
            false
        }
        Err(_) => false,
    }
}

/// One module per decoder: `name: Message, a valid message, its check`.
macro_rules! decoders {
    ($($name:ident: $msg:ty, $valid:expr, $check:expr;)*) => {$(
        mod $name {
            use super::*;

            proptest! {
                #![proptest_config(ProptestConfig {
                    cases: CASES,
                    failure_persistence: None,
                    ..ProptestConfig::default()
                })]

                #[test]
                fn arbitrary_bytes(
                    bytes in proptest::collection::vec(any::<u8>(), size_of::<$msg>())
                ) {
                    $check(&from_bytes::<$msg>(&bytes));
                }

                #[test]
                fn mutations_of_a_valid_message(bytes in mutated(to_bytes(&$valid))) {
                    $check(&from_bytes::<$msg>(&bytes));
                }
            }

            /// The mutations start from a message the decoder accepts.
            #[test]
            fn the_valid_message_is_accepted() {
                let valid: $msg = $valid;
                assert!($check(&valid));
                assert_eq!(from_bytes::<$msg>(&to_bytes(&valid)), valid);
            }
        }
    )*};
}

decoders! {
    spec: EnvSpecMsg, valid_spec(), check_spec;
    status: EnvStatusMsg, valid_status(), check_status;
    response: EnvResponse, valid_response(), check_response;
    request: EnvRequest, valid_request(), check_request;
    transition: TransitionMsg, valid_transition(), check_transition;
    registration_answer: RegisterResponse, valid_registration_answer(), check_registration_answer;
}
