//! The actor's per-step path allocates nothing of its own once warm: a counting global
//! allocator counts this thread's heap allocations over many steps of an actor, over many
//! decodes of env-server replies, and over transitions published through the actor's
//! adder (which may allocate only what iceoryx2's own loan and send allocate). It also
//! checks the adder's pending transition, kept across retries.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use lcrl_actor::remote::PublishAdder;
use lcrl_actor::{Actor, Adder, Exploration, TransitionView};
use lcrl_nn::{Activation, Layout as NetLayout, Mlp};
use lcrl_physics::{Env, EnvError, EnvSpec, Objective, PendulumEnv, Step};
use lcrl_proto::iceoryx2::port::update_connections::UpdateConnections as _;
use lcrl_proto::runtime::{self, RuntimeServiceNames, TransitionMsg};
use lcrl_proto::{EnvResponse, Envelope, ProtoError, Reply, RequestKind, RunId, Status};

/// Counts the allocations (and reallocations) of the thread that makes them, so tests
/// running side by side do not see each other's.
struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

fn count() {
    let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
}

// SAFETY: every call is passed on to the system allocator unchanged; counting touches a
// const thread-local without a destructor, which allocates nothing.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations this thread made in `f`.
fn allocations(f: impl FnOnce()) -> u64 {
    let before = ALLOCATIONS.with(Cell::get);
    f();
    ALLOCATIONS.with(Cell::get) - before
}

/// A small environment that fills the caller's buffers (as `RemoteEnv` does): 3
/// observations, 1 action, 2 objectives, 2 observables; episodes of 7 steps, which end
/// terminated or truncated in turn.
struct InPlace {
    spec: EnvSpec,
    state: [f64; 3],
    steps: u32,
    episodes: u32,
}

impl InPlace {
    fn new() -> Self {
        let mut spec = PendulumEnv::new(Objective::Reward, 2.0, 1)
            .expect("pendulum")
            .spec()
            .clone();
        spec.objective_names = vec!["a".into(), "b".into()];
        Self {
            spec,
            state: [0.0; 3],
            steps: 0,
            episodes: 0,
        }
    }
}

impl Env for InPlace {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        let mut obs = Vec::new();
        self.reset_into(seed, &mut obs)?;
        Ok(obs)
    }
    fn reset_into(&mut self, _seed: Option<u64>, obs: &mut Vec<f64>) -> Result<(), EnvError> {
        self.episodes += 1;
        self.steps = 0;
        self.state = [0.5, -0.25, f64::from(self.episodes % 5)];
        obs.clear();
        obs.extend_from_slice(&self.state);
        Ok(())
    }
    fn reset_to(&mut self, _state: &[f64]) -> Result<Vec<f64>, EnvError> {
        Err(EnvError::NotReset)
    }
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        let mut step = Step::empty();
        self.step_into(action, &mut step)?;
        Ok(step)
    }
    fn step_into(&mut self, action: &[f64], out: &mut Step) -> Result<(), EnvError> {
        lcrl_physics::env::check_vector("action", action, 1)?;
        self.steps += 1;
        for x in &mut self.state {
            *x = 0.9 * *x + action[0];
        }
        let ended = self.steps == 7;
        out.next_obs.clear();
        out.next_obs.extend_from_slice(&self.state);
        out.reward.clear();
        out.reward
            .extend_from_slice(&[-self.state[0].abs(), -action[0].abs()]);
        out.observables.clear();
        out.observables
            .extend_from_slice(&[self.state[1], self.state[2]]);
        out.constraint = -self.state[2].abs();
        out.terminated = ended && self.episodes.is_multiple_of(2);
        out.truncated = ended && !self.episodes.is_multiple_of(2);
        Ok(())
    }
}

/// Sums what it is handed (so nothing is optimised away), allocating nothing.
#[derive(Default)]
struct Sum {
    transitions: u64,
    total: f64,
    terminal: u64,
}

impl Adder for Sum {
    type Error = std::convert::Infallible;
    fn add(&mut self, t: &TransitionView<'_>) -> Result<(), Self::Error> {
        self.transitions += 1;
        self.terminal += u64::from(t.done == 1.0);
        let fields = [
            t.obs,
            t.action,
            t.reward,
            t.next_obs,
            t.observables,
            t.alpha,
        ];
        self.total += fields
            .iter()
            .flat_map(|f| f.iter())
            .map(|&x| f64::from(x))
            .sum::<f64>();
        Ok(())
    }
}

#[test]
fn an_actor_step_allocates_nothing_once_warm() {
    for preferences in [0, 2] {
        // π(s) or, with preference weights, π(s | α): 3 observations and 2 weights.
        let inputs = 3 + preferences;
        let layout = NetLayout::mlp(inputs, &[16, 16], 1, Activation::Tanh).expect("layout");
        let exploration = Exploration {
            warmup: 5,
            sigma: 0.3,
            decay: 0.9,
            decay_every: 50,
            decades: 0.0,
        };
        let mut actor =
            Actor::new(Mlp::new(layout, 3), exploration, 11).with_preferences(preferences);
        let (mut env, mut adder) = (InPlace::new(), Sum::default());
        let mut step = |actor: &mut Actor| {
            let outcome = actor.step(&mut env, &mut adder).expect("step");
            assert_eq!(outcome.reward.len(), 2);
        };
        // Warm: the buffers grow to the env's lengths, the policy's scratch rows appear.
        for _ in 0..30 {
            step(&mut actor);
        }
        let steps = 1000;
        let made = allocations(|| {
            for _ in 0..steps {
                step(&mut actor);
            }
        });
        assert_eq!(
            made, 0,
            "{made} allocations in {steps} steps (preferences {preferences})"
        );
        assert_eq!(adder.transitions, 30 + steps);
        assert!(adder.total.is_finite());
        // Episodes ended (every 7 steps, half of them terminal) and were reset in the
        // measured steps too.
        assert!(adder.terminal > 50, "{} terminal steps", adder.terminal);
        assert_eq!(u64::from(env.episodes), (30 + steps).div_ceil(7));
    }
}

fn response(status: Status, message: &str) -> EnvResponse {
    let request = Envelope::request(RequestKind::Step, 1, 2, 3);
    let mut r = EnvResponse::refusal(&request, status, message);
    r.obs_len = 8;
    r.reward_len = 2;
    r.observables_len = 3;
    r.obs[..8].copy_from_slice(&[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]);
    r.reward[..2].copy_from_slice(&[-1.0, -2.0]);
    r.observables[..3].copy_from_slice(&[1050.0, 20.0, 1e-5]);
    r.constraint = -0.5;
    r.terminated = 1;
    r
}

#[test]
fn reply_decoding_allocates_nothing_once_warm_and_refuses_as_before() {
    let ok = response(Status::Ok, "");
    let refused = response(Status::ChangeLimited, "action 3 moved by 0.4 (at most 0.1)");
    let mut reply = Reply::empty();
    reply.decode_into(&refused).expect("a valid refusal");
    reply.decode_into(&ok).expect("a valid reply");
    let made = allocations(|| {
        for i in 0..1000 {
            let response = if i % 3 == 0 { &refused } else { &ok };
            reply.decode_into(response).expect("valid");
            assert_eq!(reply.obs.len(), 8);
        }
    });
    assert_eq!(made, 0, "{made} allocations in 1000 decodes");
    // The reused reply is what a fresh decode gives.
    reply.decode_into(&refused).expect("valid");
    assert_eq!(reply, Reply::decode(&refused).expect("valid"));
    assert_eq!(reply.message, "action 3 moved by 0.4 (at most 0.1)");
    reply.decode_into(&ok).expect("valid");
    assert_eq!(reply, Reply::decode(&ok).expect("valid"));
    assert!(reply.message.is_empty() && reply.terminated && reply.reward == [-1.0, -2.0]);

    // A hostile reply is refused with the errors a fresh decode gives, and leaves the
    // reused reply as it was.
    let before = reply.clone();
    let mut hostile = Vec::new();
    for (field, value) in [("obs", 9_999u32), ("reward", 5), ("observables", 65)] {
        let mut r = ok;
        match field {
            "obs" => r.obs_len = value,
            "reward" => r.reward_len = value,
            _ => r.observables_len = value,
        }
        hostile.push(r);
    }
    let mut unknown = ok;
    unknown.status = 0xdead;
    hostile.push(unknown);
    for r in &hostile {
        let fresh = Reply::decode(r).expect_err("hostile");
        let reused = reply.decode_into(r).expect_err("hostile");
        assert_eq!(reused.to_string(), fresh.to_string());
        assert!(matches!(
            reused,
            ProtoError::TooLarge { .. } | ProtoError::UnknownStatus(0xdead)
        ));
        assert_eq!(reply, before);
    }
}

/// Publishing through the actor's adder allocates no more than iceoryx2 itself does to
/// loan and send a sample (`send_copy` of a ready message, notify, receive): the adder
/// adds nothing of its own per transition.
#[test]
fn publishing_a_transition_adds_no_allocation_to_iceoryx2s_own() {
    let run = RunId::new(&format!("alloc{}", std::process::id())).expect("run id");
    struct Release(RunId);
    impl Drop for Release {
        fn drop(&mut self) {
            let _ = self.0.release();
        }
    }
    let _release = Release(run.clone());
    let names = RuntimeServiceNames::new(&run);
    let node = runtime::run_node(&run).expect("node");
    let service = runtime::transition_service(&node, &names).expect("service");
    let subscriber = runtime::transition_subscriber(&service).expect("subscriber");
    let publisher = runtime::transition_publisher(&service).expect("publisher");
    let raw = runtime::transition_publisher(&service).expect("second publisher");
    let notifier = runtime::notifier(&node, &names.transitions_ready).expect("notifier");
    let raw_notifier = runtime::notifier(&node, &names.transitions_ready).expect("notifier");
    // The subscriber came first: the publishers connect to it now.
    let _ = publisher.update_connections();
    let _ = raw.update_connections();
    let mut adder = PublishAdder::new(publisher, notifier, 4, 0x1ca7, 0x70c3);
    let (obs, next_obs) = ([0.1f32; 8], [0.2f32; 8]);
    let t = TransitionView {
        obs: &obs,
        action: &[0.3; 8],
        reward: &[-1.0],
        next_obs: &next_obs,
        done: 1.0,
        observables: &[1050.0, 20.0, 0.0],
        alpha: &[],
    };
    let drain = |expected: &mut u64| {
        while let Some(sample) = subscriber.receive().expect("receive") {
            let msg = sample.payload();
            if msg.actor_id == 4 {
                *expected += 1;
                assert_eq!(msg.sequence, *expected, "in order, none lost");
                assert_eq!((msg.incarnation, msg.token), (0x1ca7, 0x70c3));
                assert_eq!(msg.view().expect("valid").next_obs, next_obs);
            }
        }
    };
    let mut ready = TransitionMsg::zeroed();
    ready.fill(5, 1, &t).expect("fits");
    let (mut seen, n) = (0u64, 500u64);
    let mut rounds = |seen: &mut u64| {
        let adder_allocations = allocations(|| {
            for _ in 0..n {
                adder.add(&t).expect("publish");
                drain(seen);
            }
        });
        let iceoryx2_allocations = allocations(|| {
            for _ in 0..n {
                assert_eq!(raw.send_copy(ready).expect("send"), 1);
                let _ = raw_notifier.notify();
                drain(&mut 0);
            }
        });
        (adder_allocations, iceoryx2_allocations)
    };
    rounds(&mut seen);
    let (adder_allocations, iceoryx2_allocations) = rounds(&mut seen);
    assert_eq!(adder.sent, 2 * n);
    assert_eq!(seen, 2 * n);
    assert!(!adder.has_pending());
    eprintln!(
        "per transition: the adder {:.2} allocations, iceoryx2's send_copy {:.2}",
        adder_allocations as f64 / n as f64,
        iceoryx2_allocations as f64 / n as f64
    );
    assert!(
        adder_allocations <= iceoryx2_allocations,
        "the adder made {adder_allocations} allocations in {n} transitions, iceoryx2 alone \
         {iceoryx2_allocations}"
    );
    drop((adder, raw, raw_notifier, subscriber, service, node));
}

/// A transition no learner took stays pending (its loaned sample is gone with the send), is
/// retried from the adder's copy until a learner is there, and arrives once, whole, under
/// its own sequence number; only delivered transitions count as sent.
#[test]
fn a_pending_transition_is_sent_once_a_learner_connects() {
    let run = RunId::new(&format!("pend{}", std::process::id())).expect("run id");
    struct Release(RunId);
    impl Drop for Release {
        fn drop(&mut self) {
            let _ = self.0.release();
        }
    }
    let _release = Release(run.clone());
    let names = RuntimeServiceNames::new(&run);
    let node = runtime::run_node(&run).expect("node");
    let service = runtime::transition_service(&node, &names).expect("service");
    let publisher = runtime::transition_publisher(&service).expect("publisher");
    let notifier = runtime::notifier(&node, &names.transitions_ready).expect("notifier");
    let mut adder = PublishAdder::new(publisher, notifier, 2, 0xabc, 0xdef);
    // The values of transition `x`, owned, and the view of them the adder gets.
    struct Values([f32; 2], [f32; 1], [f32; 1], [f32; 2], [f32; 3]);
    impl Values {
        fn new(x: f32) -> Self {
            Self([x, x + 1.0], [x / 10.0], [-x], [x + 2.0, x + 3.0], [x; 3])
        }
        fn view(&self) -> TransitionView<'_> {
            TransitionView {
                obs: &self.0,
                action: &self.1,
                reward: &self.2,
                next_obs: &self.3,
                done: 0.0,
                observables: &self.4,
                alpha: &[0.25, 0.75],
            }
        }
    }
    let t = Values::new;
    adder
        .add(&t(1.0).view())
        .expect("no learner is not an error");
    assert!(adder.has_pending() && adder.sent == 0);
    assert!(!adder.retry_pending().expect("still no learner"));
    assert!(adder.has_pending() && adder.sent == 0);

    let subscriber = runtime::transition_subscriber(&service).expect("subscriber");
    assert!(adder.retry_pending().expect("a learner now"));
    assert!(!adder.has_pending() && adder.sent == 1);
    assert!(adder.retry_pending().expect("nothing pending"));
    adder.add(&t(5.0).view()).expect("publish");
    assert_eq!(adder.sent, 2);
    let mut got = Vec::new();
    while let Some(sample) = subscriber.receive().expect("receive") {
        got.push(*sample.payload());
    }
    assert_eq!(got.len(), 2, "each transition once");
    for (msg, (sequence, x)) in got.iter().zip([(1, 1.0f32), (2, 5.0)]) {
        assert_eq!(
            (msg.actor_id, msg.incarnation, msg.token, msg.sequence),
            (2, 0xabc, 0xdef, sequence)
        );
        let view = msg.view().expect("valid");
        let values = t(x);
        let expected = values.view();
        assert_eq!(
            (view.obs, view.action, view.reward, view.next_obs),
            (
                expected.obs,
                expected.action,
                expected.reward,
                expected.next_obs
            )
        );
        assert_eq!(
            (view.observables, view.alpha),
            (expected.observables, expected.alpha)
        );
        // Nothing but zeros past the valid lengths.
        assert!(
            msg.obs[2..]
                .iter()
                .chain(&msg.next_obs[2..])
                .all(|&v| v == 0.0)
        );
    }
    drop((adder, subscriber, service, node));
}
