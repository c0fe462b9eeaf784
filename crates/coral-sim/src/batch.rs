//! Batched stepping of N environments across threads.
//!
//! Buffers are allocated once and written in place; each rayon worker owns
//! disjoint rows (the envs zipped with the matching chunks of every buffer),
//! so no locks and no unsafe. Env i draws its episodes from its own seed
//! stream (base seed + i), which makes results bit-identical for any thread
//! count.
//!
//! With the camera enabled ([`crate::camera`]), each env renders its frame
//! in the same pass, into one `n_envs x height x width` buffer; an env whose
//! episode ends renders its last frame into `terminal_camera` first.

use std::sync::Arc;

use std::sync::atomic::{AtomicU64, Ordering};

use rayon::iter::Either;
use rayon::prelude::*;

use crate::camera::Camera;
use crate::traffic::AgentBody;
use crate::config::{EnvConfig, StageParams, TerminationReason};
use crate::env::{Env, EpisodeSummary};
use crate::episode::EpisodeSpec;
use crate::error::{Result, SimError};
use crate::quantities::N_QUANTITIES;
use crate::vehicle::Action;
use crate::world::World;

/// Where envs get their episodes.
#[derive(Debug, Clone)]
pub enum EpisodeSource {
    /// Sampled at the current stage's distances; env i's k-th episode uses
    /// seed `mix(derive_seed(base_seed, TRAIN_STREAMS, i), k)`.
    Sampled { base_seed: u64 },
    /// A fixed list (evaluation), played once: env i plays a contiguous
    /// block of [`list_share`] entries, in list order, and goes idle when its
    /// block is done. The blocks have the sizes stable-baselines3's
    /// `evaluate_policy` counts per env (`(len + i) / N`), so a list of `n`
    /// entries serves exactly `evaluate_policy(n_eval_episodes=n)`.
    List(Arc<Vec<EpisodeSpec>>),
    /// The same blocks, each played over and over (env i never goes idle).
    Loop(Arc<Vec<EpisodeSpec>>),
}

impl EpisodeSource {
    /// The episode list, for the list sources.
    pub fn list(&self) -> Option<&Arc<Vec<EpisodeSpec>>> {
        match self {
            EpisodeSource::Sampled { .. } => None,
            EpisodeSource::List(l) | EpisodeSource::Loop(l) => Some(l),
        }
    }
}

/// Env `i`'s block of a `len`-entry list dealt to `n` envs: (first entry,
/// entry count). Earlier envs get the smaller blocks, as
/// stable-baselines3's `evaluate_policy` expects.
pub fn list_share(len: usize, n: usize, i: usize) -> (usize, usize) {
    let first: usize = (0..i).map(|j| (len + j) / n).sum();
    (first, (len + i) / n)
}

/// Done codes written per env and step.
pub const RUNNING: u8 = 0;
pub const TERMINATED: u8 = 1;
pub const TRUNCATED: u8 = 2;

/// Envs per rayon task: below this, splitting costs more than it saves.
const MIN_ENVS_PER_TASK: usize = 4;

/// One env's share of every buffer in a step, with its index: slot, obs,
/// terminal obs, quantities, done, reason, action, camera frame, terminal
/// camera frame.
type StepRow<'a> = (
    usize,
    ((((((((&'a mut Slot, &'a mut [f32]), &'a mut [f32]), &'a mut [f32]), &'a mut u8), &'a mut u8), &'a Action), &'a mut [u8]), &'a mut [u8]),
);

/// One env's share of the buffers a reset writes: slot, obs, camera frame.
type ResetRow<'a> = (usize, ((&'a mut Slot, &'a mut [f32]), &'a mut [u8]));

/// Bumped in a forked child process: thread pools made before the fork have
/// no threads there (fork copies only the calling thread), so a batch made
/// before it rebuilds its pool instead of waiting on workers that are gone.
static FORK_GENERATION: AtomicU64 = AtomicU64::new(0);

/// Call in the child after `fork()` (the Python binding registers it with
/// `os.register_at_fork`).
pub fn note_fork_in_child() {
    FORK_GENERATION.fetch_add(1, Ordering::SeqCst);
}

/// Runs `f` in `pool`, or in rayon's global pool when there is none.
fn in_pool<R: Send>(pool: Option<&rayon::ThreadPool>, f: impl FnOnce() -> R + Send) -> R {
    match pool {
        Some(p) => p.install(f),
        None => f(),
    }
}

/// Domain of the training envs' episode streams (see [`derive_seed`]).
pub const TRAIN_STREAMS: &str = "train";

/// FNV-1a hash of a domain name: the key that separates derived streams.
fn domain_key(domain: &str) -> u64 {
    domain.bytes().fold(0xCBF2_9CE4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01B3))
}

/// The seed of stream `index` of `domain` under run seed `seed`: two
/// SplitMix rounds over (seed, domain, index), so that streams of different
/// run seeds, domains or indices are unrelated (env i of seed s is not env
/// i - 1 of seed s + 1, and no training stream is an evaluation list's).
pub fn derive_seed(seed: u64, domain: &str, index: u64) -> u64 {
    mix(mix(seed, domain_key(domain)), index)
}

/// SplitMix64 finaliser: decorrelates consecutive seeds.
pub fn mix(a: u64, b: u64) -> u64 {
    let mut z = a.wrapping_add(b.wrapping_mul(0x9E37_79B9_7F4A_7C15)).wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

struct Slot {
    env: Env,
    /// Episodes started by this env so far.
    started: u64,
    active: bool,
    /// The current episode has not been stepped yet: a reset without a
    /// seed keeps it instead of skipping it (Gymnasium's reset after an
    /// auto-reset, or right after construction).
    fresh: bool,
    /// List position of the current episode (list sources).
    list_index: Option<usize>,
    /// Vehicle pose (x, y, yaw) at the end of the last finished episode.
    terminal_pose: [f64; 3],
    /// The traffic's bodies at the end of the last finished episode (its
    /// capacity kept, so that episode ends do not allocate).
    terminal_agents: Vec<AgentBody>,
    summary: Option<EpisodeSummary>,
    /// The env's camera (its scratch space), when enabled.
    camera: Option<Camera>,
}

impl Slot {
    /// Renders the env's current view, its traffic included, into `frame`
    /// (no-op without a camera).
    fn render(&mut self, frame: &mut [u8]) -> Result<()> {
        if let Some(cam) = &mut self.camera {
            let st = self.env.vehicle().state();
            cam.render_with_agents(self.env.world(), self.env.traffic().bodies(), st.position, st.yaw_rad, frame)?;
        }
        Ok(())
    }
}

/// The per-env rows of a camera buffer: `frame_len`-byte chunks, or empty
/// slices when the camera is off (so the batch zips the same way either way).
fn camera_rows(buf: &mut [u8], frame_len: usize, n: usize) -> impl Iterator<Item = &mut [u8]> {
    if frame_len > 0 {
        Either::Left(buf.chunks_mut(frame_len))
    } else {
        Either::Right(std::iter::repeat_with(<&mut [u8]>::default).take(n))
    }
}

fn camera_rows_par(buf: &mut [u8], frame_len: usize, n: usize) -> impl IndexedParallelIterator<Item = &mut [u8]> {
    if frame_len > 0 {
        Either::Left(buf.par_chunks_mut(frame_len))
    } else {
        Either::Right((0..n).into_par_iter().map(|_| <&mut [u8]>::default()))
    }
}

pub struct BatchEnv {
    slots: Vec<Slot>,
    /// A dedicated pool for `threads >= 2`; `None` with `serial == false`
    /// uses rayon's global pool.
    pool: Option<rayon::ThreadPool>,
    /// `threads == 1`: step in the calling thread, no pool hand-off.
    serial: bool,
    /// Requested thread count (0 = all cores) and the fork generation the
    /// pool belongs to.
    threads: usize,
    pool_generation: u64,
    source: EpisodeSource,
    obs_dim: usize,
    obs: Vec<f32>,
    terminal_obs: Vec<f32>,
    quantities: Vec<f32>,
    done: Vec<u8>,
    reason: Vec<u8>,
    actions: Vec<Action>,
    /// Bytes per camera frame (0: camera off).
    frame_len: usize,
    camera: Vec<u8>,
    terminal_camera: Vec<u8>,
}

impl BatchEnv {
    /// `threads = 0` uses rayon's global pool; 1 steps serially.
    pub fn new(world: Arc<World>, cfg: EnvConfig, n_envs: usize, threads: usize, source: EpisodeSource) -> Result<BatchEnv> {
        if n_envs == 0 {
            return Err(SimError::config("n_envs", 0, "must be >= 1"));
        }
        if let Some(l) = source.list() {
            if l.is_empty() {
                return Err(SimError::config("episodes", "[]", "episode list is empty"));
            }
            if matches!(source, EpisodeSource::Loop(_)) && l.len() < n_envs {
                // An env with an empty block would have nothing to loop over.
                return Err(SimError::config(
                    "episodes",
                    l.len(),
                    format!("a looped list needs at least one entry per env ({n_envs} envs)"),
                ));
            }
        }
        let generation = FORK_GENERATION.load(Ordering::SeqCst);
        let pool = match threads {
            // After a fork rayon's global pool has no workers in this process.
            0 if generation == 0 => None,
            1 => None,
            t => Some(build_pool(t)?),
        };
        let cam_cfg = cfg.camera;
        let frame_len = if cam_cfg.enabled { cam_cfg.frame_len() } else { 0 };
        if frame_len > 0 {
            // Built here, once, rather than inside the first parallel step.
            world.ground_raster();
        }
        let mut slots = Vec::with_capacity(n_envs);
        for _ in 0..n_envs {
            let camera = if frame_len > 0 { Some(Camera::new(cam_cfg)?) } else { None };
            slots.push(Slot {
                env: Env::new(world.clone(), cfg.clone())?,
                started: 0,
                active: false,
                fresh: false,
                list_index: None,
                terminal_pose: [0.0; 3],
                terminal_agents: Vec::new(),
                summary: None,
                camera,
            });
        }
        let obs_dim = slots[0].env.obs_dim();
        Ok(BatchEnv {
            slots,
            pool,
            serial: threads == 1,
            threads,
            pool_generation: generation,
            source,
            obs_dim,
            obs: vec![0.0; n_envs * obs_dim],
            terminal_obs: vec![0.0; n_envs * obs_dim],
            quantities: vec![0.0; n_envs * N_QUANTITIES],
            done: vec![RUNNING; n_envs],
            reason: vec![0; n_envs],
            actions: vec![Action::default(); n_envs],
            frame_len,
            camera: vec![0; n_envs * frame_len],
            terminal_camera: vec![0; n_envs * frame_len],
        })
    }

    pub fn n_envs(&self) -> usize {
        self.slots.len()
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// Observation each env ended its last episode with (valid where done).
    pub fn terminal_obs(&self) -> &[f32] {
        &self.terminal_obs
    }

    pub fn quantities(&self) -> &[f32] {
        &self.quantities
    }

    /// Camera frames after the last step or reset, `n_envs x height x
    /// width` class ids (see [`crate::camera`]); an error when the camera is
    /// disabled.
    pub fn camera(&self) -> Result<&[u8]> {
        self.check_camera()?;
        Ok(&self.camera)
    }

    /// The last frame of each env whose episode ended on the last step
    /// (valid where done), laid out like [`BatchEnv::camera`].
    pub fn terminal_camera(&self) -> Result<&[u8]> {
        self.check_camera()?;
        Ok(&self.terminal_camera)
    }

    /// (height, width) of the camera frames, when the camera is enabled.
    pub fn camera_shape(&self) -> Option<(usize, usize)> {
        let c = &self.slots[0].env.config().camera;
        (self.frame_len > 0).then_some((c.height_px, c.width_px))
    }

    fn check_camera(&self) -> Result<()> {
        if self.frame_len == 0 {
            return Err(SimError::config("camera.enabled", false, "camera is disabled; set config camera.enabled = true"));
        }
        Ok(())
    }

    /// Per env: [`RUNNING`], [`TERMINATED`] or [`TRUNCATED`] for the last step.
    pub fn done(&self) -> &[u8] {
        &self.done
    }

    /// Per env: the [`TerminationReason`] code of the last step (0 = none).
    pub fn reasons(&self) -> &[u8] {
        &self.reason
    }

    /// Whether env i still has episodes to play (always, when sampling).
    pub fn active(&self, i: usize) -> bool {
        self.slots[i].active
    }

    /// Episodes env i has started so far: its position in its stream.
    pub fn started(&self, i: usize) -> u64 {
        self.slots[i].started
    }

    /// Puts env i back where it was: the `started`-th episode of its stream
    /// is `episode`, and `actions` (steer, throttle, brake per step, as
    /// stepped) were applied since it began. The simulator is deterministic,
    /// so replaying them from the episode's start rebuilds the exact state
    /// (vehicle, route progress, counters, lights) without serializing it:
    /// this is how a training checkpoint resumes exactly. `stages` are the
    /// curriculum stages in force during the episode: `(k, stage)` applies
    /// from replayed step k on (the first at step 0; empty: the env's
    /// current stage throughout), since the termination tolerances and the
    /// off-route criterion it counted under decide the state. The env ends
    /// on the last stage given. Fails if the episode ends during the replay
    /// (the actions do not belong to it).
    pub fn restore(
        &mut self,
        i: usize,
        started: u64,
        episode: EpisodeSpec,
        actions: &[f32],
        stages: &[(usize, StageParams)],
    ) -> Result<()> {
        let n = self.slots.len();
        if i >= n {
            return Err(SimError::input(format!("env index {i} out of range ({n} envs)")));
        }
        if actions.len() % 3 != 0 {
            return Err(SimError::input(format!("restore: {} action values is not a whole number of steps", actions.len())));
        }
        if started == 0 {
            return Err(SimError::input("restore: started must be >= 1 (the episode being played is one)"));
        }
        let dim = self.obs_dim;
        let fl = self.frame_len;
        let slot = &mut self.slots[i];
        let obs = &mut self.obs[i * dim..(i + 1) * dim];
        let q = &mut self.quantities[i * N_QUANTITIES..(i + 1) * N_QUANTITIES];
        let mut next_stage = 0;
        let mut apply_stages = |env: &mut Env, k: usize| -> Result<()> {
            while next_stage < stages.len() && stages[next_stage].0 <= k {
                env.set_stage(stages[next_stage].1)?;
                next_stage += 1;
            }
            Ok(())
        };
        apply_stages(&mut slot.env, 0)?;
        slot.env.reset(episode, obs)?;
        for (k, a) in actions.chunks_exact(3).enumerate() {
            apply_stages(&mut slot.env, k)?;
            let act = Action { steer: a[0], throttle: a[1], brake: a[2] }.clamped()?;
            if let Some(why) = slot.env.step(act, obs, q)? {
                return Err(SimError::episode(format!(
                    "restore: env {i}'s episode ended ({why:?}) at replayed step {} of {}",
                    k + 1,
                    actions.len() / 3
                )));
            }
        }
        apply_stages(&mut slot.env, usize::MAX)?;
        slot.started = started;
        slot.active = true;
        slot.fresh = actions.is_empty();
        slot.list_index = None;
        slot.summary = None;
        self.done[i] = RUNNING;
        self.reason[i] = 0;
        if actions.is_empty() {
            q.fill(0.0);
        }
        let frame = if fl > 0 { &mut self.camera[i * fl..(i + 1) * fl] } else { &mut [][..] };
        slot.render(frame)
    }

    /// Vehicle pose (x, y in m, yaw in rad) env i ended its last episode
    /// with (valid where done, like `terminal_obs`).
    pub fn terminal_pose(&self, i: usize) -> [f64; 3] {
        self.slots[i].terminal_pose
    }

    /// Env i's other road users at the end of its last finished episode
    /// (what [`BatchEnv::terminal_camera`] drew), as
    /// [`crate::traffic::Traffic::bodies`] gives them while it runs.
    pub fn terminal_agents(&self, i: usize) -> &[AgentBody] {
        &self.slots[i].terminal_agents
    }

    /// [`Env::static_lidar`] of env `i`: its LiDAR bins now, without the
    /// other road users.
    pub fn static_lidar(&mut self, i: usize, out: &mut [f32]) -> Result<()> {
        let n = self.slots.len();
        let slot = self.slots.get_mut(i).ok_or_else(|| SimError::input(format!("env index {i} out of range ({n} envs)")))?;
        slot.env.static_lidar(out)
    }

    /// List position of the episode env i is playing (list sources, while
    /// active).
    pub fn list_index(&self, i: usize) -> Option<usize> {
        let s = &self.slots[i];
        if s.active {
            s.list_index
        } else {
            None
        }
    }

    /// Summary of the episode env i finished on the last step.
    pub fn summary(&self, i: usize) -> Option<&EpisodeSummary> {
        if self.done[i] != RUNNING {
            self.slots[i].summary.as_ref()
        } else {
            None
        }
    }

    pub fn env(&self, i: usize) -> &Env {
        &self.slots[i].env
    }

    pub fn source(&self) -> &EpisodeSource {
        &self.source
    }

    /// Sets every env's stage (the next `reset` then starts new-stage episodes
    /// everywhere); checks it by sampling one episode so that an
    /// impossible distance range fails here, not mid-rollout.
    pub fn set_stage(&mut self, stage: StageParams) -> Result<()> {
        stage.validate()?;
        if matches!(self.source, EpisodeSource::Sampled { .. }) {
            let mut probe = self.slots[0].env.config().clone();
            probe.stage = stage;
            let e = Env::new(self.slots[0].env.world().clone(), probe)?;
            e.sample_episode(0)?;
        }
        for s in &mut self.slots {
            s.env.set_stage(stage)?;
            // An episode sampled for the old stage is not kept by a reset.
            s.fresh = false;
        }
        Ok(())
    }

    /// Starts a new episode in every env. With `seed`, each env's episode
    /// stream restarts (sampling from that base seed, a list from the first
    /// entry of each env's block). Without, each env that has stepped in its
    /// current episode abandons it and goes on to the next of its stream,
    /// while an episode not stepped yet (just started, by construction or
    /// auto-reset) is kept: nothing is skipped. An env whose list block is
    /// used up stays idle.
    pub fn reset(&mut self, seed: Option<u64>) -> Result<()> {
        if let (Some(s), EpisodeSource::Sampled { base_seed }) = (seed, &mut self.source) {
            *base_seed = s;
        }
        self.ensure_pool()?;
        let source = self.source.clone();
        let n = self.slots.len();
        let dim = self.obs_dim;
        self.done.fill(RUNNING);
        self.reason.fill(0);
        self.quantities.fill(0.0);
        let pool = self.pool.as_ref();
        let serial = self.serial;
        let restart = seed.is_some();
        let fl = self.frame_len;
        let work = |(i, ((slot, o), cam)): ResetRow<'_>| {
            slot.summary = None;
            if restart {
                slot.started = 0;
            } else if slot.fresh && slot.active {
                // Keep the unstepped episode: its first observation and
                // camera frame are still in the buffers, written when it
                // started (nothing else writes an env's row in between).
                return Ok(());
            }
            start_next(slot, i, n, &source, o)?;
            if slot.active {
                slot.render(cam)?;
            }
            Ok(())
        };
        let (slots, obs, camera) = (&mut self.slots, &mut self.obs, &mut self.camera);
        if serial {
            slots.iter_mut().zip(obs.chunks_mut(dim)).zip(camera_rows(camera, fl, n)).enumerate().try_for_each(work)
        } else {
            in_pool(pool, || {
                slots
                    .par_iter_mut()
                    .zip(obs.par_chunks_mut(dim))
                    .zip(camera_rows_par(camera, fl, n))
                    .enumerate()
                    .with_min_len(MIN_ENVS_PER_TASK)
                    .try_for_each(work)
            })
        }
    }

    /// Steps every active env with its row of `actions` (n_envs x 3: steer,
    /// throttle, brake). Every action is checked before any env moves, so a
    /// rejected call leaves the batch as it was. Finished envs start their
    /// next episode at once; their last observation goes to `terminal_obs`.
    pub fn step(&mut self, actions: &[f32]) -> Result<()> {
        let n = self.slots.len();
        if actions.len() != 3 * n {
            return Err(SimError::input(format!("actions have {} values, expected {} ({n} envs x 3)", actions.len(), 3 * n)));
        }
        for (i, a) in actions.chunks_exact(3).enumerate() {
            let act = Action { steer: a[0], throttle: a[1], brake: a[2] };
            self.actions[i] = act.clamped().map_err(|e| SimError::input(format!("env {i}: {e}")))?;
        }
        self.ensure_pool()?;
        let source = &self.source;
        let dim = self.obs_dim;
        let fl = self.frame_len;
        let work = |(i, ((((((((slot, o), t), q), d), r), a), cam), tcam)): StepRow<'_>| -> Result<()> {
            *d = RUNNING;
            *r = 0;
            if !slot.active {
                return Ok(());
            }
            slot.fresh = false;
            if let Some(why) = slot.env.step(*a, o, q)? {
                *d = if why.is_truncation() { TRUNCATED } else { TERMINATED };
                *r = why as u8;
                slot.summary = slot.env.summary();
                let st = slot.env.vehicle().state();
                slot.terminal_pose = [st.position.x, st.position.y, st.yaw_rad];
                slot.terminal_agents.clear();
                slot.terminal_agents.extend_from_slice(slot.env.traffic().bodies());
                t.copy_from_slice(o);
                slot.render(tcam)?;
                start_next(slot, i, n, source, o)?;
                if !slot.active {
                    // No next episode: the frame stays the last one seen.
                    cam.copy_from_slice(tcam);
                    return Ok(());
                }
            }
            slot.render(cam)
        };
        let Self { slots, pool, serial, obs, terminal_obs, quantities, done, reason, actions, camera, terminal_camera, .. } =
            self;
        if *serial {
            slots
                .iter_mut()
                .zip(obs.chunks_mut(dim))
                .zip(terminal_obs.chunks_mut(dim))
                .zip(quantities.chunks_mut(N_QUANTITIES))
                .zip(done.iter_mut())
                .zip(reason.iter_mut())
                .zip(actions.iter())
                .zip(camera_rows(camera, fl, n))
                .zip(camera_rows(terminal_camera, fl, n))
                .enumerate()
                .try_for_each(work)
        } else {
            in_pool(pool.as_ref(), || {
                slots
                    .par_iter_mut()
                    .zip(obs.par_chunks_mut(dim))
                    .zip(terminal_obs.par_chunks_mut(dim))
                    .zip(quantities.par_chunks_mut(N_QUANTITIES))
                    .zip(done.par_iter_mut())
                    .zip(reason.par_iter_mut())
                    .zip(actions.par_iter())
                    .zip(camera_rows_par(camera, fl, n))
                    .zip(camera_rows_par(terminal_camera, fl, n))
                    .enumerate()
                    .with_min_len(MIN_ENVS_PER_TASK)
                    .try_for_each(work)
            })
        }
    }

    /// Rebuilds the pool in a process forked after it was made.
    fn ensure_pool(&mut self) -> Result<()> {
        let generation = FORK_GENERATION.load(Ordering::SeqCst);
        if generation != self.pool_generation && !self.serial {
            self.pool = Some(build_pool(self.threads)?);
            self.pool_generation = generation;
        }
        Ok(())
    }

    /// The reference autopilot's action for every env (n_envs x 3).
    pub fn autopilot_actions(&self, params: &crate::agents::AutopilotParams, out: &mut [f32]) -> Result<()> {
        if out.len() != 3 * self.slots.len() {
            return Err(SimError::input(format!("autopilot output has {} values, expected {}", out.len(), 3 * self.slots.len())));
        }
        for (slot, o) in self.slots.iter().zip(out.chunks_exact_mut(3)) {
            let a = match slot.env.autopilot_view() {
                Some(v) if slot.active => crate::agents::autopilot_action(&v, params),
                _ => Action::default(),
            };
            o.copy_from_slice(&[a.steer, a.throttle, a.brake]);
        }
        Ok(())
    }
}

/// A pool of `threads` workers (0 = one per core).
fn build_pool(threads: usize) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| SimError::config("threads", threads, e.to_string()))
}

/// Starts env i's next episode, or marks it idle when its list share is done.
fn start_next(slot: &mut Slot, i: usize, n: usize, source: &EpisodeSource, obs: &mut [f32]) -> Result<()> {
    let k = slot.started as usize;
    let position = match source {
        EpisodeSource::Sampled { .. } => None,
        EpisodeSource::List(list) => {
            let (first, count) = list_share(list.len(), n, i);
            (k < count).then_some(first + k)
        }
        EpisodeSource::Loop(list) => {
            let (first, count) = list_share(list.len(), n, i);
            Some(first + k % count)
        }
    };
    let episode = match (source, position) {
        (EpisodeSource::Sampled { base_seed }, _) => {
            Some(slot.env.sample_episode(mix(derive_seed(*base_seed, TRAIN_STREAMS, i as u64), k as u64))?)
        }
        (_, Some(p)) => source.list().map(|l| l[p].clone()),
        (_, None) => None,
    };
    slot.list_index = position;
    match episode {
        Some(ep) => {
            slot.started += 1;
            slot.active = true;
            slot.fresh = true;
            slot.env.reset(ep, obs)
        }
        None => {
            slot.active = false;
            slot.fresh = false;
            Ok(())
        }
    }
}

/// Name of a reason code written by [`BatchEnv::reasons`].
pub fn reason_from_code(code: u8) -> Option<TerminationReason> {
    TerminationReason::ALL.into_iter().find(|r| *r as u8 == code)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::AutopilotParams;
    use crate::test_maps::{self, NetOpts};

    fn grid_world() -> Arc<World> {
        let o = NetOpts { lanes_per_dir: 2, ..Default::default() };
        Arc::new(World::new(test_maps::grid("grid4", 4, 80.0, &o), vec![]).unwrap())
    }

    fn cfg() -> EnvConfig {
        let mut c = EnvConfig::default();
        c.stage.d_min_m = 20.0;
        c.stage.d_max_m = 40.0;
        c
    }

    /// Runs `steps` autopilot steps and returns every observation, quantity
    /// and done flag written.
    fn trace(threads: usize, seed: u64, steps: usize) -> (Vec<f32>, Vec<f32>, Vec<u8>) {
        trace_with(cfg(), threads, seed, steps)
    }

    fn traffic_cfg() -> EnvConfig {
        let mut c = cfg();
        c.stage.d_min_m = 70.0;
        c.stage.d_max_m = 100.0;
        c.traffic.vehicles_per_km = 12.0;
        // Half the episodes with a vehicle stalled on the route (the grid
        // has no kerb lanes, so no parked ones).
        c.traffic.stalled_probability = 0.5;
        // Pedestrians on the sidewalks, at the crossings and mid-block.
        c.traffic.pedestrians_per_km = 15.0;
        c.traffic.jaywalk_per_min = 1.0;
        c
    }

    fn trace_with(c: EnvConfig, threads: usize, seed: u64, steps: usize) -> (Vec<f32>, Vec<f32>, Vec<u8>) {
        let mut b = BatchEnv::new(grid_world(), c, 13, threads, EpisodeSource::Sampled { base_seed: seed }).unwrap();
        b.reset(None).unwrap();
        let mut acts = vec![0.0; 3 * b.n_envs()];
        let (mut o, mut q, mut d) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..steps {
            b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
            b.step(&acts).unwrap();
            o.extend_from_slice(b.obs());
            q.extend_from_slice(b.quantities());
            d.extend_from_slice(b.done());
        }
        (o, q, d)
    }

    #[test]
    fn bit_identical_for_any_thread_count() {
        let a = trace(1, 5, 400);
        let b = trace(2, 5, 400);
        let c = trace(0, 5, 400);
        assert!(a.2.iter().any(|&d| d != RUNNING), "some episodes ended");
        assert_eq!(a.0.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), b.0.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
        assert_eq!(a.1.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), b.1.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
        assert_eq!(a, c);
        let other = trace(2, 6, 50);
        assert_ne!(a.0[..other.0.len()], other.0[..]);
    }

    #[test]
    fn traffic_is_bit_identical_for_any_thread_count() {
        let a = trace_with(traffic_cfg(), 1, 5, 400);
        let b = trace_with(traffic_cfg(), 2, 5, 400);
        let c = trace_with(traffic_cfg(), 0, 5, 400);
        let q = crate::quantities::Q::AgentAheadDistance as usize;
        assert!(a.1.chunks(N_QUANTITIES).any(|r| r[q] >= 0.0), "NPCs were met on the routes");
        let mut b1 = BatchEnv::new(grid_world(), traffic_cfg(), 1, 1, EpisodeSource::Sampled { base_seed: 5 }).unwrap();
        b1.reset(None).unwrap();
        assert!(b1.env(0).traffic().n_pedestrians() >= 10, "pedestrians in the trace");
        assert_eq!(a, b);
        assert_eq!(a, c);
        // And traffic changes what the ego sees.
        assert_ne!(a.0, trace(1, 5, 400).0);
    }

    /// A batch of 3 run for 300 autopilot steps, and env 1's episode in
    /// progress: (batch, action buffer, stream position, spec, its actions).
    fn record_env1(cfg: EnvConfig) -> (BatchEnv, Vec<f32>, u64, EpisodeSpec, Vec<f32>) {
        let mut a = BatchEnv::new(grid_world(), cfg, 3, 1, EpisodeSource::Sampled { base_seed: 4 }).unwrap();
        a.reset(None).unwrap();
        let mut acts = vec![0.0f32; 9];
        let mut recorded: Vec<f32> = Vec::new();
        let mut started = a.started(1);
        let mut episode = a.env(1).episode().unwrap().clone();
        for _ in 0..300 {
            a.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
            a.step(&acts).unwrap();
            if a.done()[1] != RUNNING {
                recorded.clear();
                started = a.started(1);
                episode = a.env(1).episode().unwrap().clone();
            } else {
                recorded.extend_from_slice(&acts[3..6]);
            }
        }
        assert!(!recorded.is_empty());
        (a, acts, started, episode, recorded)
    }

    #[test]
    fn restore_replays_an_episode_with_traffic_to_the_exact_state() {
        let (mut a, mut acts, started, episode, recorded) = record_env1(traffic_cfg());
        // The spec goes through JSON, as a checkpoint stores it.
        let episode = EpisodeSpec::from_json(&episode.to_json()).unwrap();
        let mut b = BatchEnv::new(grid_world(), traffic_cfg(), 3, 1, EpisodeSource::Sampled { base_seed: 4 }).unwrap();
        b.reset(None).unwrap();
        b.restore(1, started, episode, &recorded, &[]).unwrap();
        let dim = a.obs_dim();
        let poses = |x: &BatchEnv| -> Vec<(u64, u64)> {
            x.env(1).traffic().bodies().iter().map(|b| (b.center.x.to_bits(), b.center.y.to_bits())).collect()
        };
        assert_eq!(&a.obs()[dim..2 * dim], &b.obs()[dim..2 * dim]);
        assert_eq!(poses(&a), poses(&b));
        assert!(!poses(&a).is_empty());
        for _ in 0..400 {
            a.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
            let mut step = [0.0f32; 9];
            step[3..6].copy_from_slice(&acts[3..6]);
            a.step(&step).unwrap();
            b.step(&step).unwrap();
            assert_eq!(&a.obs()[dim..2 * dim], &b.obs()[dim..2 * dim]);
            assert_eq!(&a.quantities()[N_QUANTITIES..2 * N_QUANTITIES], &b.quantities()[N_QUANTITIES..2 * N_QUANTITIES]);
            assert_eq!(poses(&a), poses(&b));
        }
    }

    #[test]
    fn auto_reset_keeps_terminal_observation_and_summary() {
        let mut b = BatchEnv::new(grid_world(), cfg(), 4, 1, EpisodeSource::Sampled { base_seed: 1 }).unwrap();
        b.reset(None).unwrap();
        let mut acts = vec![0.0; 12];
        let mut finished = 0;
        for _ in 0..2000 {
            b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
            let before: Vec<u64> = (0..4).map(|i| b.env(i).episode().unwrap().seed).collect();
            b.step(&acts).unwrap();
            for (i, &seed_before) in before.iter().enumerate() {
                if b.done()[i] != RUNNING {
                    finished += 1;
                    let s = b.summary(i).unwrap();
                    assert_eq!(s.seed, seed_before, "summary of the episode that ended");
                    assert_eq!(reason_from_code(b.reasons()[i]), Some(s.reason));
                    let d = b.obs_dim();
                    let term = &b.terminal_obs()[i * d..(i + 1) * d];
                    let new = &b.obs()[i * d..(i + 1) * d];
                    assert_ne!(term, new, "a new episode started");
                    assert_ne!(b.env(i).episode().unwrap().seed, seed_before);
                } else {
                    assert!(b.summary(i).is_none());
                }
            }
        }
        assert!(finished >= 8, "{finished} episodes");
    }

    #[test]
    fn rejected_actions_leave_the_batch_unchanged() {
        let mut b = BatchEnv::new(grid_world(), cfg(), 3, 1, EpisodeSource::Sampled { base_seed: 1 }).unwrap();
        b.reset(None).unwrap();
        let obs = b.obs().to_vec();
        let mut acts = vec![0.0, 0.5, 0.0, 0.0, 0.5, 0.0, 0.0, f32::NAN, 0.0];
        let e = b.step(&acts).unwrap_err().to_string();
        assert!(e.contains("env 2") && e.contains("throttle"), "{e}");
        assert_eq!(b.obs(), &obs[..]);
        assert!(b.step(&acts[..6]).unwrap_err().to_string().contains("expected 9"));
        acts[7] = 0.5;
        b.step(&acts).unwrap();
    }

    #[test]
    fn episode_list_is_played_in_order_then_envs_go_idle() {
        let w = grid_world();
        let s = crate::episode::EpisodeSampler::new(&w.map, Default::default()).unwrap();
        let eps: Vec<EpisodeSpec> = (0..5).map(|k| s.sample(k, 10.0, 20.0).unwrap()).collect();
        let mut c = cfg();
        c.mode = crate::config::Mode::Eval;
        let mut b = BatchEnv::new(w, c, 2, 1, EpisodeSource::List(Arc::new(eps.clone()))).unwrap();
        b.reset(None).unwrap();
        let mut acts = vec![0.0; 6];
        let mut seen = Vec::new();
        for _ in 0..5000 {
            if !b.active(0) && !b.active(1) {
                break;
            }
            b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
            b.step(&acts).unwrap();
            for i in 0..2 {
                if let Some(s) = b.summary(i) {
                    seen.push((i, s.seed));
                }
            }
        }
        let mut seeds: Vec<u64> = seen.iter().map(|x| x.1).collect();
        seeds.sort();
        assert_eq!(seeds, vec![0, 1, 2, 3, 4]);
        // Env 0 plays list entries 0, 1; env 1 plays 2, 3, 4 (the block
        // sizes evaluate_policy counts), each block in order.
        let env0: Vec<u64> = seen.iter().filter(|x| x.0 == 0).map(|x| x.1).collect();
        let env1: Vec<u64> = seen.iter().filter(|x| x.0 == 1).map(|x| x.1).collect();
        assert_eq!((env0, env1), (vec![0, 1], vec![2, 3, 4]));
    }

    #[test]
    fn training_streams_of_different_seeds_and_evaluation_lists_are_unrelated() {
        use std::collections::HashSet;
        // Episode seeds of 16 training envs x 50 episodes, for run seeds 0-3.
        let train: Vec<HashSet<u64>> = (0..4u64)
            .map(|s| (0..16u64).flat_map(|i| (0..50u64).map(move |k| mix(derive_seed(s, TRAIN_STREAMS, i), k))).collect())
            .collect();
        for a in 0..4 {
            for b in a + 1..4 {
                assert!(train[a].is_disjoint(&train[b]), "run seeds {a} and {b} share training episodes");
            }
        }
        // Evaluation lists (`World.sample_episodes(n, .., seed)`: episode k of
        // list seed s is mix(s, k)) for list seeds 0-9999 meet no training
        // episode of these runs.
        for s in 0..10_000u64 {
            for k in 0..100u64 {
                assert!(train.iter().all(|t| !t.contains(&mix(s, k))), "list seed {s} entry {k} is a training episode");
            }
        }
        assert_ne!(derive_seed(0, "train", 1), derive_seed(1, "train", 0));
        assert_ne!(derive_seed(0, "train", 0), derive_seed(0, "stage_eval", 0));
    }

    #[test]
    fn restore_replays_an_episode_to_the_exact_state() {
        // Run a batch for a while, record env 1's episode and actions, rebuild
        // it in a fresh batch, and step both on: bit-identical from there.
        let (mut a, mut acts, started, episode, recorded) = record_env1(cfg());
        let mut b = BatchEnv::new(grid_world(), cfg(), 3, 1, EpisodeSource::Sampled { base_seed: 4 }).unwrap();
        b.reset(None).unwrap();
        b.restore(1, started, episode.clone(), &recorded, &[]).unwrap();
        let dim = a.obs_dim();
        assert_eq!(&a.obs()[dim..2 * dim], &b.obs()[dim..2 * dim]);
        for _ in 0..400 {
            a.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
            // Env 1 gets the autopilot's action in both batches; the others idle.
            let mut step = [0.0f32; 9];
            step[3..6].copy_from_slice(&acts[3..6]);
            a.step(&step).unwrap();
            b.step(&step).unwrap();
            assert_eq!(&a.obs()[dim..2 * dim], &b.obs()[dim..2 * dim]);
            assert_eq!(a.done()[1], b.done()[1]);
            assert_eq!(a.started(1), b.started(1), "the next episodes of the stream follow");
        }
        // Actions that end the episode are not this episode's.
        let mut c = BatchEnv::new(grid_world(), cfg(), 3, 1, EpisodeSource::Sampled { base_seed: 4 }).unwrap();
        c.reset(None).unwrap();
        let long = vec![0.0f32; 3 * 6000];
        let err = c.restore(1, started, episode, &long, &[]).unwrap_err().to_string();
        assert!(err.contains("ended"), "{err}");
    }

    #[test]
    fn list_shares_are_contiguous_and_sized_as_evaluate_policy_counts() {
        for (len, n) in [(5, 2), (100, 16), (3, 4), (7, 7), (1, 1)] {
            let mut next = 0;
            for i in 0..n {
                let (first, count) = list_share(len, n, i);
                assert_eq!((first, count), (next, (len + i) / n), "len {len}, n {n}, env {i}");
                next += count;
            }
            assert_eq!(next, len);
        }
    }

    fn list_batch(n_envs: usize, n_eps: u64, looped: bool) -> (BatchEnv, Vec<EpisodeSpec>) {
        let w = grid_world();
        let s = crate::episode::EpisodeSampler::new(&w.map, Default::default()).unwrap();
        let eps: Vec<EpisodeSpec> = (0..n_eps).map(|k| s.sample(k, 10.0, 20.0).unwrap()).collect();
        let mut c = cfg();
        c.mode = crate::config::Mode::Eval;
        let l = Arc::new(eps.clone());
        let src = if looped { EpisodeSource::Loop(l) } else { EpisodeSource::List(l) };
        let mut b = BatchEnv::new(w, c, n_envs, 1, src).unwrap();
        b.reset(None).unwrap();
        (b, eps)
    }

    #[test]
    fn reset_without_seed_keeps_an_episode_not_stepped_yet() {
        let (mut b, _) = list_batch(1, 4, false);
        assert_eq!(b.list_index(0), Some(0));
        // Right after construction: kept.
        b.reset(None).unwrap();
        assert_eq!(b.list_index(0), Some(0));
        // Stepped: abandoned for the next entry, which is then kept.
        b.step(&[0.0, 0.0, 0.0]).unwrap();
        b.reset(None).unwrap();
        assert_eq!(b.list_index(0), Some(1));
        b.reset(None).unwrap();
        assert_eq!(b.list_index(0), Some(1));
        // A seed restarts the stream.
        b.reset(Some(3)).unwrap();
        assert_eq!(b.list_index(0), Some(0));
        // An auto-reset's new episode is kept by the next reset.
        let mut acts = vec![0.0; 3];
        loop {
            b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
            b.step(&acts).unwrap();
            if b.done()[0] != RUNNING {
                break;
            }
        }
        assert_eq!(b.list_index(0), Some(1));
        b.reset(None).unwrap();
        assert_eq!(b.list_index(0), Some(1));
        // Used up: idle.
        for _ in 0..3 {
            b.step(&[0.0, 0.0, 0.0]).unwrap();
            b.reset(None).unwrap();
        }
        assert!(!b.active(0));
        assert_eq!(b.list_index(0), None);
    }

    #[test]
    fn a_looped_list_replays_each_block() {
        let (mut b, eps) = list_batch(2, 5, true);
        let mut seen = [Vec::new(), Vec::new()];
        for _ in 0..8 {
            for (i, s) in seen.iter_mut().enumerate() {
                s.push(b.list_index(i).unwrap());
            }
            b.step(&[0.0; 6]).unwrap();
            b.reset(None).unwrap();
        }
        assert_eq!(seen[0], vec![0, 1, 0, 1, 0, 1, 0, 1]);
        assert_eq!(seen[1], vec![2, 3, 4, 2, 3, 4, 2, 3]);
        assert!(b.active(0) && b.active(1));
        let w = grid_world();
        let too_short = EpisodeSource::Loop(Arc::new(eps[..1].to_vec()));
        let err = BatchEnv::new(w, cfg(), 2, 1, too_short).err().expect("a looped list shorter than the batch is refused");
        assert!(err.to_string().contains("at least one entry per env"), "{err}");
    }

    #[test]
    fn a_thousand_envs() {
        let mut b = BatchEnv::new(grid_world(), cfg(), 1024, 0, EpisodeSource::Sampled { base_seed: 9 }).unwrap();
        b.reset(None).unwrap();
        let mut acts = vec![0.0; 3 * 1024];
        for _ in 0..5 {
            b.autopilot_actions(&AutopilotParams::default(), &mut acts).unwrap();
            b.step(&acts).unwrap();
        }
        assert_eq!(b.obs().len(), 1024 * b.obs_dim());
        assert!(b.quantities().chunks(N_QUANTITIES).all(|q| q[crate::quantities::Q::EpisodeStep as usize] == 5.0));
    }

    #[test]
    fn bad_construction_is_rejected() {
        assert!(BatchEnv::new(grid_world(), cfg(), 0, 1, EpisodeSource::Sampled { base_seed: 0 }).is_err());
        assert!(BatchEnv::new(grid_world(), cfg(), 1, 1, EpisodeSource::List(Arc::new(vec![]))).is_err());
        let mut b = BatchEnv::new(grid_world(), cfg(), 1, 1, EpisodeSource::Sampled { base_seed: 0 }).unwrap();
        let mut st = cfg().stage;
        st.d_min_m = 5000.0;
        st.d_max_m = 6000.0;
        assert!(b.set_stage(st).is_err(), "an impossible range fails at once");
    }
}
