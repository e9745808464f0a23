//! The learner's training loop, on the training thread: transitions in, updates, the
//! policy out. [`train_loop`] reads like the loop it runs; [`LearnerLoop`] holds the state
//! its phases share.

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use lcrl_actor::Exploration;
use lcrl_actor::remote::RemoteEnv;
use lcrl_physics::{Env, EnvSpec, Linac, Problem};
use lcrl_proto::Termination;
use lcrl_proto::runtime::{self, PolicyHeader, RunSettings, TransitionMsg};

use crate::admission::{self, Refusal};
use crate::budget::{Candidate, StepBudget};
use crate::checkpoint::{self, Resumed};
use crate::config::{TrainConfig, agent_shape, seeds};
use crate::diagnostics::{EpisodeReturns, LoopState};
use crate::intake::Intake;
use crate::learner::Learner;
use crate::metrics::Evaluation;
use crate::run::{
    PolicyIo, Progress, RunDir, RunEnd, Setup, Summary, TrainError, finish_run, setup,
};
use crate::scoring::Scorer;
use crate::transport::{Arrival, TransportStats};

use super::checkpoint_writer::Snapshot;
use super::liveness::Liveness;
use super::ports::{Claim, Ports};
use super::served::ServedEvaluation;
use super::{
    BUDGET_REFRESH, DistributedError, DistributedOptions, EVALUATION_ACTOR_ID, EvaluateOn, IDLE,
    TrainingLink, choose_evaluate_on, handshake, machine_record, weights_hash,
};

/// Which actors the learner can place in the step budget, and where.
pub(super) struct Placement {
    /// A resumed learner does not know how far the actors that outlived its predecessor
    /// went: it places each once it hears from it.
    pub(super) resuming: bool,
    /// Actors heard from since this process started.
    pub(super) heard: BTreeSet<u64>,
    /// Incarnations that registered with this process.
    pub(super) registered_here: BTreeSet<(u64, u64)>,
}

impl Placement {
    /// The live registered incarnations (`gone`: ids whose process is gone), each with the
    /// last sequence number this learner has seen of it, 0 for one that sent nothing yet.
    pub(super) fn candidates(&self, stats: &TransportStats, liveness: &Liveness) -> Vec<Candidate> {
        let now = Instant::now();
        stats
            .registry
            .actors
            .iter()
            .filter(|(id, _)| !liveness.gone.contains(id))
            .map(|(&actor_id, r)| {
                let taken = match stats.incarnation.get(&actor_id) {
                    Some(&seen) if seen == r.incarnation => (!self.resuming
                        || self.heard.contains(&actor_id))
                    .then(|| stats.last_sequence.get(&actor_id).copied().unwrap_or(0)),
                    // Registered, nothing heard yet: a new incarnation starts at 0.
                    _ => (!self.resuming
                        || self.registered_here.contains(&(actor_id, r.incarnation)))
                    .then_some(0),
                };
                Candidate {
                    actor_id,
                    incarnation: r.incarnation,
                    taken,
                    idle: liveness
                        .last_heard
                        .get(&actor_id)
                        .is_none_or(|t| now.duration_since(*t) >= IDLE),
                }
            })
            .collect()
    }
}

/// Sequence numbers accounted for: each actor's last, summed.
pub(super) fn accounted(stats: &TransportStats) -> u64 {
    stats.last_sequence.values().sum()
}

/// The training loop, on the training thread: it owns every iceoryx2 port.
///
/// It waits for transitions in the listener's own blocking `timed_wait`, not through
/// [`lcrl_proto::wake::AsyncListener`] on the runtime: the subscriber that the wake-up is
/// for must live on this thread (ipc ports are not `Send`), so an async wait would have to
/// cross threads on every wake-up — once per transition in lockstep — for nothing gained;
/// the blocking wait sleeps in the kernel on the same file descriptor (no spin), and its
/// slice bounds how late the loop sees a signal or refreshes late joiners' history.
pub(super) fn train_loop(
    cfg: &TrainConfig,
    out: &Path,
    progress: &mut dyn Progress,
    options: &DistributedOptions,
    termination: Termination,
    link: &TrainingLink,
) -> Result<(Summary, TransportStats), DistributedError> {
    let mut state = LearnerLoop::open(cfg, out, options, termination, link)?;
    state.publish_first_policy()?;
    while state.inserted < cfg.steps {
        state.stop_if_requested()?;
        state.refresh_late_joiners();
        // Everything waiting goes into the intake when it runs dry; it hands transitions
        // out taking turns over the actors (see [`Intake`]).
        match state.intake.pop() {
            None => state.between_transitions()?,
            Some(msg) => state.take(&msg, progress)?,
        }
    }
    progress.finish();
    state.end()
}

/// What the phases of [`train_loop`] share: the run's configuration and directory, the
/// learner, the ports and the counts of what arrived.
struct LearnerLoop<'a> {
    cfg: &'a TrainConfig,
    options: &'a DistributedOptions,
    termination: Termination,
    link: &'a TrainingLink,
    spec: EnvSpec,
    cebaf: Option<(&'static Problem, Linac)>,
    pareto: Option<&'static Problem>,
    policy_io: PolicyIo,
    learner: Learner,
    run: RunDir,
    stats: TransportStats,
    liveness: Liveness,
    placement: Placement,
    budget: StepBudget,
    header: PolicyHeader,
    intake: Intake,
    ports: Ports,
    /// The actors' exploration schedule: told to each actor once, with its registration,
    /// and read here for the σ their latest transitions were explored with.
    exploration: Exploration,
    settings: RunSettings,
    scorer: Scorer,
    evaluate_on: EvaluateOn,
    served: Option<ServedEvaluation>,
    /// Training episodes' returns, per actor.
    returns: EpisodeReturns,
    inserted: u64,
    since_publish: u64,
    next_checkpoint: u64,
    last_refresh: Instant,
    last_publish: Instant,
    started: Instant,
    wall_before: f64,
}

impl<'a> LearnerLoop<'a> {
    /// Everything before the first policy: the checks, the learner (restored on a resume),
    /// the run claimed, its directory, the ports and the evaluation's environment.
    fn open(
        cfg: &'a TrainConfig,
        out: &Path,
        options: &'a DistributedOptions,
        termination: Termination,
        link: &'a TrainingLink,
    ) -> Result<Self, DistributedError> {
        cfg.validate().map_err(TrainError::from)?;
        let Setup {
            eval_env,
            spec,
            cebaf,
            policy_io,
            ..
        } = setup(cfg)?;
        handshake(options, cfg, &spec, Some(termination))?;
        let shape = agent_shape(&spec, cfg);
        let pareto = crate::run::pareto_problem(cfg, &cebaf)?;
        let mut learner = Learner::new(cfg, &spec, &shape)?;

        let resumed = match options.resume {
            true => Some(checkpoint::restore(out, cfg, &mut learner, None)?),
            false => None,
        };
        // Before the run directory is reopened: a refused resume leaves it as it was.
        let evaluate_on = choose_evaluate_on(
            options.evaluate_on,
            resumed.as_ref().map(|r| r.evaluate_on_env_server),
            out,
        )?;
        // The run's one registration server: a second learner stops here, before it has
        // written anything.
        let claim = Claim::new(&options.run)?;
        let run = match &resumed {
            Some(r) => RunDir::reopen(out, cfg, r.step)?,
            None => RunDir::create(out, cfg)?,
        };
        let wall_before = resumed.as_ref().map_or(0.0, |r| r.wall_s);
        let (stats, last_eval) = restored_transport(resumed, out, &learner);
        let ports = Ports::open(claim, learner.agent().policy().params().len())?;

        let exploration = crate::run::exploration(cfg);
        let settings = RunSettings {
            actor_seed: seeds::stream(cfg.seed, seeds::ACTOR),
            env_seed: seeds::stream(cfg.seed, seeds::ENV),
            warmup: exploration.warmup,
            decay_every: exploration.decay_every,
            sigma: exploration.sigma,
            decay: exploration.decay,
            preferences: shape.reward_dim as u32,
            decades: exploration.decades,
        };
        let mut header = PolicyHeader::default();
        header.set_layout(learner.agent().policy().layout())?;
        let resuming = options.resume;
        // A window of four transition buffers per actor: more than the subscriber's buffer
        // and the learner's intake (filled from it when it runs dry) hold, so a learner that
        // stops leaves its actors blocked in a send, as the backpressure rules expect, not
        // idle at their grant; the subscriber's buffer, not the window, keeps actors near
        // the policy.
        let budget = StepBudget::new(cfg.steps, 4 * runtime::TRANSITION_BUFFER as u64, resuming);
        let placement = Placement {
            resuming,
            heard: BTreeSet::new(),
            registered_here: BTreeSet::new(),
        };
        let every = options.checkpoint_every;
        let next_checkpoint = match every {
            0 => u64::MAX,
            _ => (learner.updates() / every + 1) * every,
        };
        let (eval_env, served) = evaluation_env(evaluate_on, eval_env, options, cfg)?;
        let scorer = Scorer::new(eval_env, &spec, pareto, last_eval);
        Ok(Self {
            cfg,
            options,
            termination,
            link,
            returns: EpisodeReturns::new(spec.episode_len),
            spec,
            cebaf,
            pareto,
            policy_io,
            inserted: stats.inserted,
            learner,
            run,
            stats,
            liveness: Liveness::new(),
            placement,
            budget,
            header,
            intake: Intake::new(),
            ports,
            exploration,
            settings,
            scorer,
            evaluate_on,
            served,
            since_publish: 0,
            next_checkpoint,
            last_refresh: Instant::now(),
            last_publish: Instant::now(),
            started: Instant::now(),
            wall_before,
        })
    }

    /// The first policy, with the first grants: a new run's accounts for what was sent so
    /// far (nothing), a resumed run's is the checkpoint's, under the checkpoint's version. A
    /// lockstep actor that outlived the killed learner waits for weights accounting for a
    /// transition that died with it: this first policy accounts for everything sent before
    /// it (what the checkpoint lacks is lost), which lets such an actor go on.
    fn publish_first_policy(&mut self) -> Result<(), DistributedError> {
        let first_accounted = match self.options.resume {
            true => u64::MAX,
            false => accounted(&self.stats),
        };
        self.set_budget()?;
        self.ports.publish(
            &mut self.header,
            &mut self.stats,
            self.learner.agent(),
            first_accounted,
        )?;
        // The weights' hash lets a reader of the log tell which weights went out first (a
        // resumed run's must be its checkpoint's).
        tracing::info!(
            "run {}: first policy published: version {}, step {}, weights FNV-1a {:#018x} \
             (lockstep: {}); waiting for actors",
            self.options.run,
            self.learner.updates(),
            self.inserted,
            weights_hash(self.learner.agent().policy().params()),
            self.options.lockstep
        );
        if self.served.is_some() {
            tracing::info!(
                "evaluations every {} steps on env-server {} of run {} (actor id {:#x})",
                self.cfg.eval.every,
                self.cfg.problem,
                self.options.run,
                EVALUATION_ACTOR_ID
            );
        }
        self.link
            .status
            .inserted
            .store(self.inserted, Ordering::Relaxed);
        self.link
            .status
            .updates
            .store(self.learner.updates(), Ordering::Relaxed);
        Ok(())
    }

    /// On SIGINT/SIGTERM: between transitions the state is whole, so keep it for a resume
    /// and end the run.
    fn stop_if_requested(&mut self) -> Result<(), DistributedError> {
        if !self.termination.requested() {
            return Ok(());
        }
        let checkpointed = self.options.checkpoint_every > 0;
        if checkpointed {
            self.link.checkpoint(self.cfg, self.snapshot())?;
            self.link.checkpoints.flush()?;
            tracing::info!("interrupted at step {}: checkpoint written", self.inserted);
        }
        Err(DistributedError::Interrupted {
            step: self.inserted,
            checkpointed,
        })
    }

    /// Late joiners get the history sample only when the publisher looks for them.
    fn refresh_late_joiners(&mut self) {
        if self.last_refresh.elapsed() >= Duration::from_millis(20) {
            self.ports.refresh_connections();
            self.last_refresh = Instant::now();
        }
    }

    /// The intake ran dry: answer registrations, look at who is alive, take in what waits,
    /// and when nothing did, top up the grants and sleep until an actor sends.
    fn between_transitions(&mut self) -> Result<(), DistributedError> {
        let joined = self.ports.serve_registrations(
            &self.options.run,
            self.settings,
            &mut self.stats.registry,
        )?;
        self.liveness
            .look(&self.stats.registry, &self.link.status, self.options)?;
        // A new actor waits for its first grant: publish one now.
        let regrant = !joined.is_empty();
        for (id, incarnation) in joined {
            self.liveness.gone.remove(&id);
            // Not idle until it had time to step.
            self.liveness.last_heard.insert(id, Instant::now());
            self.placement.registered_here.insert((id, incarnation));
        }
        let took = self.ports.receive_into(&mut self.intake)?;
        if took > 0 {
            return Ok(());
        }
        // Actors at their share of the step budget wait for a policy that wants more:
        // when transitions fell short (refused, or an actor gone), say how many.
        if regrant || self.last_publish.elapsed() >= BUDGET_REFRESH {
            self.set_budget()?;
            if self.intake.is_empty() {
                self.publish()?;
            }
            self.last_publish = Instant::now();
        }
        self.ports.wait_for_transitions(Duration::from_millis(10))
    }

    /// One transition from the intake: admitted, inserted, learned from; then the policy
    /// published when due, the evaluation and the checkpoint.
    fn take(
        &mut self,
        msg: &TransitionMsg,
        progress: &mut dyn Progress,
    ) -> Result<(), DistributedError> {
        let Some(view) = self.admit(msg) else {
            return Ok(());
        };
        self.learner.insert(&view)?;
        *self
            .stats
            .received_per_actor
            .entry(msg.actor_id)
            .or_insert(0) += 1;
        self.inserted += 1;
        self.stats.inserted = self.inserted;
        if let Some(r) =
            self.returns
                .transition(msg.actor_id, msg.incarnation, view.reward, view.done >= 0.5)
        {
            self.run.diagnostics.episode_return(r);
        }
        self.learn(msg.sequence)?;
        // The last step's weights go out with the final flag at the end.
        if self.inserted < self.cfg.steps
            && (self.options.lockstep || self.since_publish >= self.options.publish_every.max(1))
        {
            self.set_budget()?;
            self.last_publish = Instant::now();
            self.publish()?;
            self.since_publish = 0;
        }
        self.score(progress)?;
        // After the step's evaluation, as in serial mode: a resume keeps metrics rows up to
        // the checkpoint's step and the checkpoint's latest evaluation is that row.
        let every = self.options.checkpoint_every;
        if every > 0
            && (self.learner.updates() >= self.next_checkpoint || self.inserted == self.cfg.steps)
        {
            self.link.checkpoint(self.cfg, self.snapshot())?;
            self.next_checkpoint = (self.learner.updates() / every + 1) * every;
        }
        Ok(())
    }

    /// The transition's view when it is to be inserted; `None` when it is refused (counted
    /// by reason) or a duplicate.
    fn admit<'m>(&mut self, msg: &'m TransitionMsg) -> Option<runtime::TransitionView<'m>> {
        let stats = &mut self.stats;
        let first_since_resume =
            self.placement.resuming && !self.placement.heard.contains(&msg.actor_id);
        // Version and layout first: nothing else is read of a message of another layout.
        let view = match admission::check_form(msg, self.learner.replay()) {
            Ok(view) => view,
            Err(reason) => {
                // A registered sender's refused transition still takes its sequence number
                // (its header is the same at any layout), so that the next one it sends
                // shows no gap: the refusal counts it already.
                if stats.registry.admits(msg) {
                    let _ = stats.arrival(
                        msg.actor_id,
                        msg.incarnation,
                        msg.sequence,
                        first_since_resume,
                    );
                }
                stats.refuse(msg.actor_id, reason);
                return None;
            }
        };
        if !stats.registry.admits(msg) {
            stats.refuse(msg.actor_id, Refusal::Unregistered);
            return None;
        }
        self.liveness
            .last_heard
            .insert(msg.actor_id, Instant::now());
        if stats.arrival(
            msg.actor_id,
            msg.incarnation,
            msg.sequence,
            first_since_resume,
        ) == Arrival::Duplicate
        {
            return None;
        }
        self.placement.heard.insert(msg.actor_id);
        // A registered sender's refused transition still counts for its sequence numbers
        // (above): a lockstep actor waits for weights accounting for it.
        if let Err(reason) = admission::check_values(&view) {
            stats.refuse(msg.actor_id, reason);
            return None;
        }
        Some(view)
    }

    /// The learner's updates for the transition just inserted (the rate limiter's), logged
    /// with the σ the actor explored with (its sequence number is the actor's step count).
    fn learn(&mut self, sequence: u64) -> Result<(), DistributedError> {
        let step = self.inserted;
        let at = LoopState {
            step,
            explore_sigma: self.exploration.sigma_at(sequence),
            replay_size: self.learner.replay().len(),
        };
        let (scorer, run, since_publish) =
            (&mut self.scorer, &mut self.run, &mut self.since_publish);
        self.learner
            .step(step, |update, agent| -> Result<(), DistributedError> {
                scorer.count_update();
                run.diagnostics.update(update, agent, at)?;
                *since_publish += 1;
                Ok(())
            })?;
        let status = &self.link.status;
        status.inserted.store(self.inserted, Ordering::Relaxed);
        status
            .updates
            .store(self.learner.updates(), Ordering::Relaxed);
        Ok(())
    }

    /// The evaluation due at this step, if one is; one on the env-server that failed for
    /// a lost server is scored again once it is back ([`ServedEvaluation::recover`]).
    fn score(&mut self, progress: &mut dyn Progress) -> Result<(), DistributedError> {
        let step = self.inserted;
        let mut restarts = 0;
        while let Err(e) = self.scorer.maybe_score(
            step,
            self.cfg,
            self.learner.agent_mut(),
            &mut self.run,
            progress,
        ) {
            match &self.served {
                Some(served) => served.recover(
                    e,
                    step,
                    &mut restarts,
                    self.options,
                    self.cfg,
                    self.termination,
                )?,
                None => return Err(e.into()),
            }
        }
        Ok(())
    }

    /// Publish the policy, accounting for every sequence number seen.
    fn publish(&mut self) -> Result<(), DistributedError> {
        let accounted = accounted(&self.stats);
        self.ports.publish(
            &mut self.header,
            &mut self.stats,
            self.learner.agent(),
            accounted,
        )
    }

    /// Top up the actors' step grants in the header ([`StepBudget`]). When a grant is
    /// released (its actor dead or restarted), the subscriber is drained into the intake
    /// first, so that what that actor sent counts as held; otherwise the subscriber's
    /// bounded buffer stays the backpressure on actors that run ahead.
    fn set_budget(&mut self) -> Result<(), DistributedError> {
        let candidates = self.placement.candidates(&self.stats, &self.liveness);
        if self.budget.may_release(&candidates) {
            self.ports.receive_into(&mut self.intake)?;
        }
        self.budget.grant(
            &mut self.header,
            self.inserted,
            self.intake.len() as u64,
            &candidates,
        );
        Ok(())
    }

    /// What a checkpoint reads of the loop's state, now.
    fn snapshot(&self) -> Snapshot<'_> {
        Snapshot {
            learner: &self.learner,
            policy_io: &self.policy_io,
            table_hash: self.spec.table_hash,
            stats: &self.stats,
            last_eval: &self.scorer.last_eval,
            wall_s: self.wall_before + self.started.elapsed().as_secs_f64(),
            evaluate_on: self.evaluate_on,
        }
    }

    /// The final policy, which tells the actors to stop; what still arrives counted; the
    /// last checkpoint on disk; then the end-of-run files and `transport.json`.
    fn end(mut self) -> Result<(Summary, TransportStats), DistributedError> {
        self.header.final_flag = 1;
        self.budget.close(&mut self.header);
        self.publish()?;
        self.stats.after_end += self.intake.len() as u64;
        self.ports.close_transitions(&mut self.stats);
        let stats = &self.stats;
        tracing::info!(
            inserted = stats.inserted,
            gaps = stats.gaps,
            duplicates = stats.duplicates,
            refused = stats.refused,
            after_end = stats.after_end,
            lost_at_restart = stats.lost_at_restart,
            restarts = stats.restarts,
            per_actor = ?stats.received_per_actor,
            "transport"
        );
        // The last checkpoint is on disk before the end-of-run files (which rewrite
        // `checkpoint.safetensors` with the same final weights) and before success is
        // reported.
        self.link.checkpoints.flush()?;
        let machine = machine_record(self.options, self.cfg);
        let summary = finish_run(RunEnd {
            cfg: self.cfg,
            run: &self.run,
            agent: self.learner.agent(),
            policy_io: &self.policy_io,
            table_hash: self.spec.table_hash,
            cebaf: self.cebaf.as_ref(),
            pareto: self.pareto,
            last_front: self.scorer.last_front.take(),
            last_eval: &self.scorer.last_eval,
            started: self.started,
            wall_before: self.wall_before,
            machine,
        })?;
        let json = serde_json::to_vec_pretty(&self.stats.public())
            .map_err(|e| TrainError::Checkpoint(e.to_string()))?;
        self.run.write("transport.json", &json)?;
        if self.served.is_some() {
            RemoteEnv::disconnect();
        }
        Ok((summary, self.stats))
    }
}

/// A resumed run's transport counts and latest evaluation (a new run's are empty), with
/// the registration key: a new run draws its own; a resumed one keeps its predecessor's,
/// so the tokens that learner handed out stay valid.
fn restored_transport(
    resumed: Option<Resumed>,
    out: &Path,
    learner: &Learner,
) -> (TransportStats, Evaluation) {
    let mut stats = TransportStats::default();
    let mut last_eval = Evaluation::default();
    if let Some(r) = resumed {
        // `checkpoint::restore` refuses a distributed resume without its runtime state.
        let runtime = r.runtime.unwrap_or_default();
        tracing::info!(
            "resumed from {} at step {}: {} updates, policy version {}, {} actors known",
            out.display(),
            r.step,
            learner.updates(),
            runtime.policy_version,
            runtime.transport.last_sequence.len()
        );
        stats = runtime.transport;
        stats.resumed_from.push(r.step);
        last_eval = r.last_eval.unwrap_or_default();
    }
    if stats.registry.key == 0 {
        stats.registry = crate::admission::Registry::new();
    }
    (stats, last_eval)
}

/// Where the evaluations are scored: the local model, or the run's env-server through a
/// machine of the learner's own. Connected on the training thread: the connection is
/// thread-local.
fn evaluation_env(
    evaluate_on: EvaluateOn,
    model: Box<dyn Env>,
    options: &DistributedOptions,
    cfg: &TrainConfig,
) -> Result<(Box<dyn Env>, Option<ServedEvaluation>), DistributedError> {
    Ok(match evaluate_on {
        EvaluateOn::Model => (model, None),
        EvaluateOn::EnvServer => {
            let served = ServedEvaluation::connect(options, cfg)?;
            (Box::new(served.clone()), Some(served))
        }
    })
}
