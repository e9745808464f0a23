//! What the learner admits into its replay buffer: registered senders and well-formed,
//! finite, in-bounds transitions. Another process's message is untrusted input: a
//! transition that fails a check is counted by its [`Refusal`] and never inserted.
//!
//! Registration ([`lcrl_proto::register`]): the learner answers an actor's request with a
//! token derived from a random run key, the actor id and the incarnation, so any transition
//! can be checked without a table lookup, and a resumed learner (which restores the key
//! from its checkpoint) accepts the tokens its killed predecessor handed out. The registry
//! remembers which process holds each id, so a second live process claiming an id in use is
//! refused, while an actor restarted after its predecessor died takes the id over.

use std::collections::BTreeMap;

use lcrl_proto::register::{RegisterRequest, RegisterStatus};
use lcrl_proto::runtime::{MAX_ACTORS, RUNTIME_VERSION, TransitionMsg, TransitionView};
use lcrl_proto::seed::mix64;
use serde::{Deserialize, Serialize};

use lcrl_agents::replay::ReplayBuffer;

/// Why a transition was refused; the names are the keys of `refused_by_reason` in
/// `transport.json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// Another runtime protocol version ([`RUNTIME_VERSION`]).
    Version,
    /// Field lengths beyond the capacities or not the run's dimensions, or `done` other than
    /// 0 or 1 (NaN included).
    Layout,
    /// The token is not the one registered for the sender's id and incarnation.
    Unregistered,
    /// A NaN or infinite value (state, action, reward, next state, observables, α).
    NonFinite,
    /// An action component outside the policy's `[−1, 1]`.
    OutOfBounds,
    /// A finite value beyond [`MAX_VALUE_MAGNITUDE`].
    TooLarge,
}

/// The largest magnitude of any value the learner admits (state, reward, next state,
/// observables, α). Finite values of 1e38 overflow the critics' squares and the optimisers'
/// moments to infinity, and one such transition in the buffer turns every weight NaN. No
/// shipped problem comes near it: the largest value any setting gives is the north linac's
/// heat at every gradient's maximum, 3.5e3 W (its energy there is 1.2e3 MeV). Squares of
/// values up to 1e6, summed over a batch, stay far inside `f32`.
pub const MAX_VALUE_MAGNITUDE: f32 = 1e6;

impl Refusal {
    pub fn name(self) -> &'static str {
        match self {
            Self::Version => "version",
            Self::Layout => "layout",
            Self::Unregistered => "unregistered",
            Self::NonFinite => "non_finite",
            Self::OutOfBounds => "out_of_bounds",
            Self::TooLarge => "too_large",
        }
    }
}

/// The checks that need no knowledge of the sender beyond the message: version and layout.
/// Run first, so that nothing else reads a message of another layout.
pub fn check_form<'a>(
    msg: &'a TransitionMsg,
    replay: &ReplayBuffer,
) -> Result<TransitionView<'a>, Refusal> {
    if msg.protocol_version != RUNTIME_VERSION {
        return Err(Refusal::Version);
    }
    let view = msg.view().map_err(|_| Refusal::Layout)?;
    replay.check_shape(&view).map_err(|_| Refusal::Layout)?;
    // A flag, not a value: anything but 0 or 1 (NaN included) is another layout.
    if view.done != 0.0 && view.done != 1.0 {
        return Err(Refusal::Layout);
    }
    Ok(view)
}

/// The checks of a registered sender's content: every value finite and within
/// [`MAX_VALUE_MAGNITUDE`], actions in `[−1, 1]`.
pub fn check_values(view: &TransitionView<'_>) -> Result<(), Refusal> {
    let fields = [
        view.obs,
        view.action,
        view.reward,
        view.next_obs,
        view.observables,
        view.alpha,
    ];
    if fields.iter().any(|f| f.iter().any(|x| !x.is_finite())) {
        return Err(Refusal::NonFinite);
    }
    if view.action.iter().any(|a| !(-1.0..=1.0).contains(a)) {
        return Err(Refusal::OutOfBounds);
    }
    if fields
        .iter()
        .any(|f| f.iter().any(|x| x.abs() > MAX_VALUE_MAGNITUDE))
    {
        return Err(Refusal::TooLarge);
    }
    Ok(())
}

/// The process that registered an actor id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Registration {
    pub incarnation: u64,
    /// Its process id; 0 when unknown (an actor that registered with a killed learner after
    /// that learner's last checkpoint: its token is valid, its process unknown).
    pub pid: u64,
    /// The process's start time (`/proc/<pid>/stat`, clock ticks since boot) when it
    /// registered: a later process under a reused pid is not the registrant.
    pub started: u64,
}

/// Most actor ids remembered; dead ones make room for new ones.
const MAX_REGISTERED: usize = 4 * MAX_ACTORS;

/// The run's registered actors and the key their tokens derive from (part of
/// `TransportStats`, so of every checkpoint; `transport.json` shows it without the key).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Registry {
    /// Random, drawn when the run starts; 0 in `transport.json`.
    pub key: u64,
    pub actors: BTreeMap<u64, Registration>,
}

impl Registry {
    /// A registry with a fresh random key (from the operating system's generator).
    pub fn new() -> Self {
        Self {
            key: rand::random::<u64>() | 1,
            actors: BTreeMap::new(),
        }
    }

    /// The token of `actor_id`'s `incarnation` in this run. Never 0, which a sender that
    /// did not register leaves in its messages.
    pub fn token(&self, actor_id: u64, incarnation: u64) -> u64 {
        let t = mix64(self.key ^ mix64(actor_id.wrapping_add(mix64(incarnation))));
        t.max(1)
    }

    /// Whether `msg` carries its sender's token. A valid token of an id this learner has
    /// not seen registered (registered with its killed predecessor) enters the registry.
    pub fn admits(&mut self, msg: &TransitionMsg) -> bool {
        if self.key == 0 || msg.token != self.token(msg.actor_id, msg.incarnation) {
            return false;
        }
        let entry = self.actors.entry(msg.actor_id).or_insert(Registration {
            incarnation: msg.incarnation,
            pid: 0,
            started: 0,
        });
        if msg.incarnation > entry.incarnation {
            *entry = Registration {
                incarnation: msg.incarnation,
                pid: 0,
                started: 0,
            };
        }
        true
    }

    /// Answer a registration: its token, or why it is refused. The same incarnation asking
    /// again (a repeated request) gets the same token; another process claiming an id held
    /// by a live one is refused.
    pub fn register(
        &mut self,
        run: &str,
        request: &RegisterRequest,
    ) -> Result<u64, (RegisterStatus, String)> {
        let id = request.actor_id;
        if let Some(held) = self.actors.get(&id)
            && held.incarnation != request.incarnation
            && held.pid != request.pid
            && held.pid != 0
            && process_alive(held.pid, held.started)
        {
            return Err((
                RegisterStatus::IdInUse,
                format!(
                    "actor id {id} of run {run} is in use by a live actor (pid {}, incarnation \
                     {:#018x}); give this actor another --actor-id",
                    held.pid, held.incarnation
                ),
            ));
        }
        if !self.actors.contains_key(&id) && self.actors.len() >= MAX_REGISTERED {
            self.actors
                .retain(|_, r| r.pid == 0 || process_alive(r.pid, r.started));
            if self.actors.len() >= MAX_REGISTERED {
                return Err((
                    RegisterStatus::TooManyActors,
                    format!("the learner of run {run} keeps {MAX_REGISTERED} live actors already"),
                ));
            }
        }
        self.actors.insert(
            id,
            Registration {
                incarnation: request.incarnation,
                pid: request.pid,
                started: process_start(request.pid).unwrap_or(0),
            },
        );
        Ok(self.token(id, request.incarnation))
    }

    /// The registered actor ids whose process is alive, and those whose process is gone.
    /// An actor of unknown process counts as alive while `heard_recently(id)` says so.
    pub fn liveness(&self, heard_recently: impl Fn(u64) -> bool) -> (Vec<u64>, Vec<u64>) {
        self.actors
            .iter()
            .map(|(&id, r)| {
                let alive = match r.pid {
                    0 => heard_recently(id),
                    pid => process_alive(pid, r.started),
                };
                (id, alive)
            })
            .fold(
                (Vec::new(), Vec::new()),
                |(mut alive, mut dead), (id, a)| {
                    if a {
                        alive.push(id);
                    } else {
                        dead.push(id);
                    }
                    (alive, dead)
                },
            )
    }
}

/// The state letter and start time of process `pid` (`/proc/<pid>/stat`); `None` when
/// there is no such process. The command name (field 2) may hold spaces and parentheses,
/// so the fields are counted from its closing parenthesis.
fn proc_stat(pid: u64) -> Option<(char, u64)> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &text[text.rfind(')')? + 1..];
    let mut fields = rest.split_whitespace();
    let state = fields.next()?.chars().next()?;
    // Field 22 of the whole line is the 20th after the command name.
    let started = fields.nth(18)?.parse().ok()?;
    Some((state, started))
}

fn process_start(pid: u64) -> Option<u64> {
    proc_stat(pid).map(|(_, started)| started)
}

/// Whether `pid` is a running (not zombie) process started at `started` (0: any start).
fn process_alive(pid: u64, started: u64) -> bool {
    match proc_stat(pid) {
        Some((state, s)) => !matches!(state, 'Z' | 'X') && (started == 0 || s == started),
        None => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(actor_id: u64, incarnation: u64, pid: u64) -> RegisterRequest {
        RegisterRequest {
            protocol_version: RUNTIME_VERSION,
            _pad: 0,
            actor_id,
            incarnation,
            pid,
        }
    }

    fn msg(actor_id: u64, incarnation: u64, token: u64) -> TransitionMsg {
        let mut m = TransitionMsg::zeroed();
        (m.actor_id, m.incarnation, m.token) = (actor_id, incarnation, token);
        m
    }

    #[test]
    fn tokens_admit_their_own_id_and_incarnation_only() {
        let mut r = Registry::new();
        let me = u64::from(std::process::id());
        let token = r.register("r", &request(3, 10, me)).expect("registered");
        assert!(r.admits(&msg(3, 10, token)));
        assert!(!r.admits(&msg(3, 11, token)), "another incarnation");
        assert!(!r.admits(&msg(4, 10, token)), "another id");
        assert!(!r.admits(&msg(3, 10, 0)), "no token");
        assert!(!r.admits(&msg(3, 10, token ^ 1)), "a wrong token");
        // Another run's key gives other tokens.
        let other = Registry::new();
        assert_ne!(other.token(3, 10), token);
        // A resumed learner (same key) admits what its predecessor handed out.
        let mut resumed = Registry {
            key: r.key,
            actors: BTreeMap::new(),
        };
        assert!(resumed.admits(&msg(3, 10, token)));
        assert_eq!(resumed.actors[&3].incarnation, 10);
        // A registry without a key (none drawn) admits nothing.
        let mut keyless = Registry::default();
        assert!(!keyless.admits(&msg(3, 10, keyless.token(3, 10))));
    }

    #[test]
    fn a_live_id_is_refused_to_another_process_and_a_dead_ones_is_taken_over() {
        let mut r = Registry::new();
        let me = u64::from(std::process::id());
        let first = r.register("R", &request(0, 100, me)).expect("first");
        // The same incarnation asking again gets the same token.
        assert_eq!(r.register("R", &request(0, 100, me)), Ok(first));
        // Another process while this one lives: refused, naming the id and the run.
        let (status, message) = r
            .register("R", &request(0, 200, me + 1))
            .expect_err("id in use");
        assert_eq!(status, RegisterStatus::IdInUse);
        assert!(message.contains("actor id 0 of run R"), "{message}");
        // A holder that is dead (a child that exited and was reaped) gives the id up.
        let mut child = std::process::Command::new("true").spawn().expect("true");
        let dead = u64::from(child.id());
        child.wait().expect("wait");
        let mut r = Registry::new();
        r.actors.insert(
            0,
            Registration {
                incarnation: 100,
                pid: dead,
                started: 0,
            },
        );
        assert!(r.register("R", &request(0, 200, me)).is_ok());
        assert_eq!(r.actors[&0].incarnation, 200);
        let (alive, gone) = r.liveness(|_| false);
        assert_eq!((alive, gone), (vec![0], vec![]));
    }

    #[test]
    fn a_reused_pid_is_not_the_registrant() {
        let me = u64::from(std::process::id());
        let started = process_start(me).expect("own start time");
        assert!(process_alive(me, started));
        assert!(process_alive(me, 0));
        assert!(!process_alive(me, started + 1));
    }

    #[test]
    fn version_and_layout_are_checked_before_anything_is_read() {
        use lcrl_agents::replay::TransitionShape;
        let shape = TransitionShape {
            obs: 2,
            action: 2,
            reward: 1,
            observables: 3,
            alpha: 0,
        };
        let replay = ReplayBuffer::new(shape, 4);
        let mut good = TransitionMsg::zeroed();
        let view = TransitionView {
            obs: &[0.5, 1.0],
            action: &[0.0, 0.0],
            reward: &[-1.0],
            next_obs: &[0.0, 0.0],
            done: 0.0,
            observables: &[0.0; 3],
            alpha: &[],
        };
        good.fill(1, 1, &view).expect("fill");
        assert!(check_form(&good, &replay).is_ok());
        let spoiled = [
            (Refusal::Version, {
                let mut m = good;
                m.protocol_version = RUNTIME_VERSION + 1;
                m
            }),
            (Refusal::Layout, {
                let mut m = good;
                m.action_len = 3;
                m
            }),
            (Refusal::Layout, {
                let mut m = good;
                m.obs_len = u32::MAX;
                m
            }),
            (Refusal::Layout, {
                let mut m = good;
                m.done = f32::NAN;
                m
            }),
        ];
        for (reason, m) in spoiled {
            assert_eq!(check_form(&m, &replay).map(|_| ()), Err(reason), "{m:?}");
        }
    }

    #[test]
    fn values_are_checked_for_finiteness_and_bounds() {
        let base = TransitionView {
            obs: &[0.5, 1.0],
            action: &[-1.0, 1.0],
            reward: &[-2.0],
            next_obs: &[0.0, 0.0],
            done: 1.0,
            observables: &[1050.0, 3.0, 0.1],
            alpha: &[],
        };
        assert_eq!(check_values(&base), Ok(()));
        for bad in [
            TransitionView {
                reward: &[f32::NAN],
                ..base
            },
            TransitionView {
                observables: &[f32::INFINITY, 0.0, 0.0],
                ..base
            },
            TransitionView {
                next_obs: &[0.0, f32::NEG_INFINITY],
                ..base
            },
            TransitionView {
                action: &[f32::NAN, 0.0],
                ..base
            },
        ] {
            assert_eq!(check_values(&bad), Err(Refusal::NonFinite), "{bad:?}");
        }
        let outside = TransitionView {
            action: &[0.0, 1.0001],
            ..base
        };
        assert_eq!(check_values(&outside), Err(Refusal::OutOfBounds));
        // Finite, but past what any update survives: the probe's 3e38, and just past the
        // bound, in every field; at the bound itself a value passes.
        for huge in [3e38f32, MAX_VALUE_MAGNITUDE * 1.0001] {
            for bad in [
                TransitionView {
                    reward: &[-huge],
                    ..base
                },
                TransitionView {
                    observables: &[huge, 3.0, 0.1],
                    ..base
                },
                TransitionView {
                    obs: &[0.5, huge],
                    ..base
                },
                TransitionView {
                    next_obs: &[-huge, 0.0],
                    ..base
                },
                TransitionView {
                    alpha: &[huge],
                    ..base
                },
            ] {
                assert_eq!(check_values(&bad), Err(Refusal::TooLarge), "{bad:?}");
            }
        }
        let at_bound = TransitionView {
            observables: &[MAX_VALUE_MAGNITUDE, -MAX_VALUE_MAGNITUDE, 0.0],
            ..base
        };
        assert_eq!(check_values(&at_bound), Ok(()));
    }
}
