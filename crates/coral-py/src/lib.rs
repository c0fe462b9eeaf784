//! `coral._sim`: thin PyO3 bindings over coral-sim.
//!
//! Arguments are converted and checked first, then the GIL is released
//! around the core call. Per-step arrays are NumPy arrays allocated once per
//! batch and overwritten in place by every step.

mod errors;

use std::sync::Arc;

use numpy::{PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use coral_sim::batch::{BatchEnv, EpisodeSource};
use coral_sim::camera::{Camera, CameraConfig, CLASS_NAMES};
use coral_sim::config::{EnvConfig, StageParams, TerminationReason};
use coral_sim::episode::{EpisodeSampler, EpisodeSpec};
use coral_sim::layout::{ObsLayout, ObsOptions};
use coral_sim::quantities::{NAMES, N_QUANTITIES};
use coral_sim::world::World;
use errors::IntoPy;

/// A road map with its static scene, shared by environments.
#[pyclass(name = "World", module = "coral._sim", frozen)]
struct PyWorld {
    inner: Arc<World>,
    load_s: f64,
}

#[pymethods]
impl PyWorld {
    /// A built-in procedural town.
    #[staticmethod]
    #[pyo3(signature = (preset = coral_sim::town::DEFAULT_PRESET.to_string(), seed = 0))]
    fn town(py: Python<'_>, preset: String, seed: u64) -> PyResult<PyWorld> {
        let t = std::time::Instant::now();
        let w = py.detach(|| World::town(&preset, seed)).py_err()?;
        Ok(PyWorld { inner: Arc::new(w), load_s: t.elapsed().as_secs_f64() })
    }

    /// An OpenDRIVE (.xodr) map. `options` is JSON of the loader options
    /// (lights: auto | from_file | synthesize | off, scene_seed,
    /// synthesize_scene, derive_sidewalks, sample_step_m).
    #[staticmethod]
    #[pyo3(signature = (path, options = "{}"))]
    fn from_xodr(py: Python<'_>, path: std::path::PathBuf, options: &str) -> PyResult<PyWorld> {
        let opts: coral_sim::xodr::XodrOptions = serde_json::from_str(options)
            .map_err(|e| errors::to_py(coral_sim::SimError::Json { context: "OpenDRIVE loader options".into(), source: e }))?;
        let t = std::time::Instant::now();
        let w = py.detach(|| World::from_xodr(&path, &opts)).py_err()?;
        Ok(PyWorld { inner: Arc::new(w), load_s: t.elapsed().as_secs_f64() })
    }

    #[getter]
    fn name(&self) -> String {
        self.inner.map.name.clone()
    }

    /// Seconds it took to load and index the map.
    #[getter]
    fn load_time_s(&self) -> f64 {
        self.load_s
    }

    /// Summary of the map: lanes by type, junctions, lights, obstacles, size.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let m = &self.inner.map;
        let d = PyDict::new(py);
        d.set_item("name", &m.name)?;
        let lanes = PyDict::new(py);
        for (k, n) in m.lane_counts() {
            lanes.set_item(k.name(), n)?;
        }
        d.set_item("lanes", lanes)?;
        d.set_item("junctions", m.junctions().len())?;
        d.set_item("light_controllers", m.controllers().len())?;
        d.set_item("traffic_lights", m.lights().len())?;
        d.set_item("obstacles", self.inner.scene.len())?;
        let (lo, hi) = m.bounds();
        d.set_item("bounds_m", ((lo.x, lo.y), (hi.x, hi.y)))?;
        Ok(d)
    }

    /// The map's geometry for drawing: lanes (type, centerline, boundaries,
    /// marks, junction), junction outlines, obstacles (as JSON-like dicts)
    /// and traffic lights (position, controller, group, stop lines).
    fn geometry<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let m = &self.inner.map;
        let pts = |p: &[coral_sim::geom::Vec2]| -> Vec<(f64, f64)> { p.iter().map(|q| (q.x, q.y)).collect() };
        let lanes = PyList::empty(py);
        for l in m.lanes() {
            let d = PyDict::new(py);
            d.set_item("id", l.id)?;
            d.set_item("road", l.road_id)?;
            d.set_item("type", l.kind.name())?;
            d.set_item("centerline", pts(l.centerline.points()))?;
            d.set_item("left", pts(l.left_boundary.points()))?;
            d.set_item("right", pts(l.right_boundary.points()))?;
            d.set_item("left_mark", format!("{:?}", l.left_mark).to_lowercase())?;
            d.set_item("right_mark", format!("{:?}", l.right_mark).to_lowercase())?;
            d.set_item("junction", l.junction)?;
            lanes.append(d)?;
        }
        let junctions = PyList::empty(py);
        for j in m.junctions() {
            junctions.append(pts(&j.outline))?;
        }
        let lights = PyList::empty(py);
        for l in m.lights() {
            let d = PyDict::new(py);
            d.set_item("id", l.id)?;
            d.set_item("position", (l.position.x, l.position.y))?;
            d.set_item("controller", l.controller)?;
            d.set_item("group", l.group)?;
            let stops = PyList::empty(py);
            for s in &l.stop_lines {
                let lane = m.lane(s.lane);
                let a = lane.centerline.frame_to_world(s.s, 0.5 * lane.width_at(s.s));
                let b = lane.centerline.frame_to_world(s.s, -0.5 * lane.width_at(s.s));
                stops.append(((a.x, a.y), (b.x, b.y)))?;
            }
            d.set_item("stop_lines", stops)?;
            lights.append(d)?;
        }
        let obstacles = serde_json::to_string(self.inner.scene.obstacles()).expect("obstacles serialize");
        let d = PyDict::new(py);
        d.set_item("lanes", lanes)?;
        d.set_item("junctions", junctions)?;
        d.set_item("lights", lights)?;
        d.set_item("obstacles_json", obstacles)?;
        Ok(d)
    }

    /// One semantic camera frame, (height, width) uint8 class ids (see
    /// `camera_classes()`), of a vehicle whose body centre is at (x, y) m
    /// with heading `yaw` rad. `config` is JSON of the camera section of the
    /// environment config (its `enabled` flag is ignored here). The world's
    /// ground raster is built on the first call.
    #[pyo3(signature = (x, y, yaw, config = "{}"))]
    fn render_camera<'py>(&self, py: Python<'py>, x: f64, y: f64, yaw: f64, config: &str) -> PyResult<Bound<'py, PyArray2<u8>>> {
        let cfg: CameraConfig = serde_json::from_str(config)
            .map_err(|e| errors::to_py(coral_sim::SimError::Json { context: "camera config".into(), source: e }))?;
        let mut cam = Camera::new(cfg).py_err()?;
        let world = self.inner.clone();
        let mut frame = vec![0u8; cfg.frame_len()];
        py.detach(|| cam.render(&world, coral_sim::geom::Vec2::new(x, y), yaw, &mut frame)).py_err()?;
        let a = PyArray2::zeros(py, [cfg.height_px, cfg.width_px], false);
        a.readwrite().as_slice_mut().expect("fresh array is contiguous").copy_from_slice(&frame);
        Ok(a)
    }

    /// Samples `n` episodes with route lengths in [d_min_m, d_max_m]; each is
    /// returned as its JSON spec. Episode k uses seed `mix(seed, k)`.
    #[pyo3(signature = (n, d_min_m, d_max_m, seed = 0))]
    fn sample_episodes(&self, py: Python<'_>, n: usize, d_min_m: f64, d_max_m: f64, seed: u64) -> PyResult<Vec<String>> {
        let world = self.inner.clone();
        py.detach(move || {
            let s = EpisodeSampler::with_planner(&world.map, world.planner(), Default::default())?;
            (0..n as u64)
                .map(|k| s.sample(coral_sim::batch::mix(seed, k), d_min_m, d_max_m).map(|e| e.to_json()))
                .collect::<Result<Vec<_>, _>>()
        })
        .py_err()
    }
}

/// N environments stepped in parallel; see `coral.env` for the Gymnasium /
/// stable-baselines3 wrappers.
#[pyclass(name = "BatchEnv", module = "coral._sim", unsendable)]
struct PyBatchEnv {
    inner: BatchEnv,
    obs: Py<PyArray2<f32>>,
    terminal_obs: Py<PyArray2<f32>>,
    quantities: Py<PyArray2<f32>>,
    done: Py<PyArray1<u8>>,
    reasons: Py<PyArray1<u8>>,
    autopilot: Py<PyArray2<f32>>,
    /// `None` with the camera disabled.
    camera: Option<CameraArrays>,
}

/// Camera frames and terminal frames, (n_envs, height, width) each.
struct CameraArrays {
    frames: Py<PyArray3<u8>>,
    terminal: Py<PyArray3<u8>>,
}

/// Copies `src` into a NumPy array allocated by the binding (contiguous).
fn copy_into<T: numpy::Element + Copy, D: numpy::ndarray::Dimension>(
    py: Python<'_>,
    dst: &Py<numpy::PyArray<T, D>>,
    src: &[T],
) -> PyResult<()> {
    let b = dst.bind(py);
    let mut w = b.readwrite();
    w.as_slice_mut().map_err(|e| errors::InputError::new_err(e.to_string()))?.copy_from_slice(src);
    Ok(())
}

/// Agent bodies as `agent_poses` rows: x, y, yaw, length, width, speed,
/// kind code (1 vehicle, 2 pedestrian: a circle of diameter length =
/// width, yaw its walking direction).
fn agent_rows<'py>(py: Python<'py>, bodies: &[coral_sim::traffic::AgentBody]) -> Bound<'py, PyArray2<f64>> {
    let a = PyArray2::zeros(py, [bodies.len(), 7], false);
    {
        let mut w = a.readwrite();
        let s = w.as_slice_mut().expect("fresh array is contiguous");
        for (k, b) in bodies.iter().enumerate() {
            let kind = match b.kind {
                coral_sim::traffic::AgentKind::Vehicle => 1.0,
                coral_sim::traffic::AgentKind::Pedestrian => 2.0,
            };
            s[7 * k..7 * k + 7].copy_from_slice(&[
                b.center.x,
                b.center.y,
                b.yaw_rad,
                2.0 * b.half_length_m,
                2.0 * b.half_width_m,
                b.speed_mps,
                kind,
            ]);
        }
    }
    a
}

impl PyBatchEnv {
    fn check_env(&self, i: usize) -> PyResult<()> {
        if i >= self.inner.n_envs() {
            return Err(errors::InputError::new_err(format!("env index {i} out of range ({} envs)", self.inner.n_envs())));
        }
        Ok(())
    }

    /// The camera arrays, or the core's "camera is disabled" error.
    fn camera_arrays(&self) -> PyResult<&CameraArrays> {
        self.inner.camera().py_err()?;
        Ok(self.camera.as_ref().expect("the arrays exist whenever the core has a camera"))
    }

    /// Copies the core buffers into the NumPy arrays (one memcpy each).
    fn publish(&self, py: Python<'_>) -> PyResult<()> {
        copy_into(py, &self.obs, self.inner.obs())?;
        // Terminal observations only change where an episode ended.
        if self.inner.done().iter().any(|&d| d != 0) {
            copy_into(py, &self.terminal_obs, self.inner.terminal_obs())?;
        }
        copy_into(py, &self.quantities, self.inner.quantities())?;
        copy_into(py, &self.done, self.inner.done())?;
        copy_into(py, &self.reasons, self.inner.reasons())?;
        if let Some(c) = &self.camera {
            copy_into(py, &c.frames, self.inner.camera().py_err()?)?;
            if self.inner.done().iter().any(|&d| d != 0) {
                copy_into(py, &c.terminal, self.inner.terminal_camera().py_err()?)?;
            }
        }
        Ok(())
    }
}

#[pymethods]
impl PyBatchEnv {
    /// `config` is an environment config as JSON (unknown keys rejected);
    /// `episodes`, if given, is a list of episode specs (JSON) to play
    /// instead of sampling: env i plays a contiguous block of it in order
    /// (`list_share`), once, or over and over with `loop = True`;
    /// `threads = 0` uses all cores.
    #[new]
    #[pyo3(signature = (world, n_envs, config = "{}", seed = 0, threads = 0, episodes = None, r#loop = false))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        world: &PyWorld,
        n_envs: usize,
        config: &str,
        seed: u64,
        threads: usize,
        episodes: Option<Vec<String>>,
        r#loop: bool,
    ) -> PyResult<PyBatchEnv> {
        let cfg = EnvConfig::from_json(config).py_err()?;
        let source = match episodes {
            None => EpisodeSource::Sampled { base_seed: seed },
            Some(list) => {
                let specs = list
                    .iter()
                    .enumerate()
                    .map(|(i, s)| EpisodeSpec::from_json(s).map_err(|e| coral_sim::SimError::episode(format!("episode {i}: {e}"))))
                    .collect::<Result<Vec<_>, _>>()
                    .py_err()?;
                if r#loop {
                    EpisodeSource::Loop(Arc::new(specs))
                } else {
                    EpisodeSource::List(Arc::new(specs))
                }
            }
        };
        if r#loop && matches!(source, EpisodeSource::Sampled { .. }) {
            return Err(errors::ConfigError::new_err("loop = True needs an episode list (episodes=...)"));
        }
        let world = world.inner.clone();
        let inner = py.detach(move || -> coral_sim::Result<BatchEnv> {
            let mut b = BatchEnv::new(world, cfg, n_envs, threads, source)?;
            b.reset(None)?;
            Ok(b)
        }).py_err()?;
        let n = inner.n_envs();
        let d = inner.obs_dim();
        let me = PyBatchEnv {
            obs: PyArray2::zeros(py, [n, d], false).unbind(),
            terminal_obs: PyArray2::zeros(py, [n, d], false).unbind(),
            quantities: PyArray2::zeros(py, [n, N_QUANTITIES], false).unbind(),
            done: PyArray1::zeros(py, [n], false).unbind(),
            reasons: PyArray1::zeros(py, [n], false).unbind(),
            autopilot: PyArray2::zeros(py, [n, 3], false).unbind(),
            camera: inner.camera_shape().map(|(h, w)| CameraArrays {
                frames: PyArray3::zeros(py, [n, h, w], false).unbind(),
                terminal: PyArray3::zeros(py, [n, h, w], false).unbind(),
            }),
            inner,
        };
        me.publish(py)?;
        Ok(me)
    }

    #[getter]
    fn n_envs(&self) -> usize {
        self.inner.n_envs()
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.inner.obs_dim()
    }

    /// Starts a new episode in every env. With `seed`, every env's episode
    /// stream restarts (sampling from base seed `seed`, a list from the
    /// start of each env's block); without, each env that has stepped in its
    /// episode goes on to the next one of its stream, and an episode not
    /// stepped yet (just started by construction or an auto-reset) is kept.
    #[pyo3(signature = (seed = None))]
    fn reset(&mut self, py: Python<'_>, seed: Option<u64>) -> PyResult<()> {
        let inner = &mut self.inner;
        py.detach(|| inner.reset(seed)).py_err()?;
        self.publish(py)
    }

    /// Steps every env with `actions`, a C-contiguous float32 array of shape
    /// (n_envs, 3): steer in [-1, 1], throttle and brake in [0, 1] (clamped;
    /// NaN or inf rejected before any env moves). Returns how many envs'
    /// episodes ended on this step, so that callers skip the per-env
    /// bookkeeping of finished episodes without scanning `done()`.
    fn step(&mut self, py: Python<'_>, actions: &Bound<'_, PyAny>) -> PyResult<usize> {
        let n = self.inner.n_envs();
        let arr: PyReadonlyArray2<f32> = actions.extract().map_err(|_| {
            let got = actions
                .getattr("dtype")
                .and_then(|d| Ok(format!("{} array of shape {}", d.str()?, actions.getattr("shape")?.str()?)))
                .unwrap_or_else(|_| actions.get_type().name().map(|n| n.to_string()).unwrap_or_default());
            errors::InputError::new_err(format!("actions must be a float32 array of shape ({n}, 3), got {got}"))
        })?;
        if arr.shape() != [n, 3] {
            return Err(errors::InputError::new_err(format!("actions must have shape ({n}, 3), got {:?}", arr.shape())));
        }
        let slice = arr.as_slice().map_err(|_| errors::InputError::new_err("actions must be C-contiguous"))?;
        let inner = &mut self.inner;
        py.detach(|| inner.step(slice)).py_err()?;
        self.publish(py)?;
        Ok(self.inner.done().iter().filter(|&&d| d != 0).count())
    }

    /// Observations after the last step or reset, shape (n_envs, obs_dim).
    /// The same array is overwritten by every step: copy what you keep.
    fn obs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        self.obs.bind(py).clone()
    }

    /// Final observations of episodes that ended on the last step.
    fn terminal_obs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        self.terminal_obs.bind(py).clone()
    }

    /// Semantic camera frames after the last step or reset, uint8 class ids
    /// of shape (n_envs, height, width); the same array is overwritten by
    /// every step. Raises ConfigError when the camera is disabled.
    fn camera<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray3<u8>>> {
        Ok(self.camera_arrays()?.frames.bind(py).clone())
    }

    /// Last camera frames of episodes that ended on the last step (valid
    /// where `done()` is non-zero), like `camera()`.
    fn terminal_camera<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray3<u8>>> {
        Ok(self.camera_arrays()?.terminal.bind(py).clone())
    }

    /// Per-step quantities, shape (n_envs, n_quantities); columns in
    /// `quantity_names()` order.
    fn quantities<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        self.quantities.bind(py).clone()
    }

    /// 0 running, 1 terminated, 2 truncated (step limit), per env.
    fn done<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<u8>> {
        self.done.bind(py).clone()
    }

    /// Termination reason codes of the last step (0 = none); see
    /// `termination_reasons()`.
    fn reasons<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<u8>> {
        self.reasons.bind(py).clone()
    }

    /// Whether env i still has episodes to play (False once its block of an
    /// episode list is used up).
    fn active(&self) -> Vec<bool> {
        (0..self.inner.n_envs()).map(|i| self.inner.active(i)).collect()
    }

    /// Per env, how many episodes it has started (its stream position).
    fn started(&self) -> Vec<u64> {
        (0..self.inner.n_envs()).map(|i| self.inner.started(i)).collect()
    }

    /// Puts env i back to step len(actions) of `episode` (JSON), the
    /// `started`-th episode of its stream, by replaying `actions`
    /// ((k, 3) float32, as stepped): a checkpoint's exact resume.
    /// `stages`: (replayed step, stage JSON) pairs, the curriculum stages in
    /// force from that step on (empty: the current stage throughout).
    #[pyo3(signature = (i, started, episode, actions, stages = Vec::new()))]
    fn restore(
        &mut self,
        py: Python<'_>,
        i: usize,
        started: u64,
        episode: &str,
        actions: &Bound<'_, PyAny>,
        stages: Vec<(usize, String)>,
    ) -> PyResult<()> {
        let arr: PyReadonlyArray2<f32> = actions
            .extract()
            .map_err(|_| errors::InputError::new_err("restore: actions must be a float32 array of shape (k, 3)"))?;
        if arr.shape()[1] != 3 {
            return Err(errors::InputError::new_err(format!("restore: actions must have shape (k, 3), got {:?}", arr.shape())));
        }
        let acts = arr.as_slice().map_err(|_| errors::InputError::new_err("restore: actions must be C-contiguous"))?.to_vec();
        let spec = EpisodeSpec::from_json(episode).py_err()?;
        let stages = stages
            .iter()
            .map(|(k, j)| {
                serde_json::from_str::<StageParams>(j)
                    .map(|st| (*k, st))
                    .map_err(|e| errors::to_py(coral_sim::SimError::Json { context: "stage parameters".into(), source: e }))
            })
            .collect::<PyResult<Vec<_>>>()?;
        let inner = &mut self.inner;
        py.detach(|| inner.restore(i, started, spec, &acts, &stages)).py_err()?;
        self.publish(py)
    }

    /// Per env, the list position of the episode it is playing (None when
    /// sampling or idle).
    fn list_index(&self) -> Vec<Option<usize>> {
        (0..self.inner.n_envs()).map(|i| self.inner.list_index(i)).collect()
    }

    /// Summaries of the episodes that ended on the last step: a list with a
    /// dict for each env that finished, None elsewhere.
    fn summaries<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let out = PyList::empty(py);
        for i in 0..self.inner.n_envs() {
            match self.inner.summary(i) {
                None => out.append(py.None())?,
                Some(s) => {
                    let d = PyDict::new(py);
                    d.set_item("seed", s.seed)?;
                    d.set_item("reason", s.reason.name())?;
                    d.set_item("steps", s.steps)?;
                    d.set_item("success", s.success)?;
                    d.set_item("collision", s.collision)?;
                    d.set_item("collision_kind", s.collision_kind.map(|k| k.name()))?;
                    d.set_item("collision_ego_fault", s.collision_ego_fault)?;
                    d.set_item("d0_m", s.d0_m)?;
                    d.set_item("d_final_m", s.d_final_m)?;
                    d.set_item("route_completion", s.route_completion)?;
                    d.set_item("mean_lateral_m", s.mean_lateral_m)?;
                    d.set_item("lane_invasions", s.lane_invasions)?;
                    d.set_item("off_route_steps", s.off_route_steps)?;
                    d.set_item("red_encounters", s.red_encounters)?;
                    d.set_item("red_violations", s.red_violations)?;
                    out.append(d)?;
                }
            }
        }
        Ok(out)
    }

    /// Vehicle pose of every env, (n_envs, 3): x, y (m), yaw (rad).
    fn poses<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let n = self.inner.n_envs();
        let a = PyArray2::zeros(py, [n, 3], false);
        {
            let mut w = a.readwrite();
            let s = w.as_slice_mut().expect("fresh array is contiguous");
            for i in 0..n {
                let st = self.inner.env(i).vehicle().state();
                s[3 * i..3 * i + 3].copy_from_slice(&[st.position.x, st.position.y, st.yaw_rad]);
            }
        }
        a
    }

    /// Vehicle pose each env ended its last episode with, (n_envs, 3): x,
    /// y (m), yaw (rad); valid where `done()` is non-zero.
    fn terminal_poses<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let n = self.inner.n_envs();
        let a = PyArray2::zeros(py, [n, 3], false);
        {
            let mut w = a.readwrite();
            let s = w.as_slice_mut().expect("fresh array is contiguous");
            for i in 0..n {
                s[3 * i..3 * i + 3].copy_from_slice(&self.inner.terminal_pose(i));
            }
        }
        a
    }

    /// The other road users of env i now, (n_agents, 7): x, y (m), yaw
    /// (rad), length, width (m), speed (m/s) and kind (1 = vehicle).
    fn agent_poses<'py>(&self, py: Python<'py>, i: usize) -> PyResult<Bound<'py, PyArray2<f64>>> {
        self.check_env(i)?;
        Ok(agent_rows(py, self.inner.env(i).traffic().bodies()))
    }

    /// `agent_poses` at the end of env i's last finished episode (valid
    /// where `done()` is non-zero, as `terminal_poses`).
    fn terminal_agent_poses<'py>(&self, py: Python<'py>, i: usize) -> PyResult<Bound<'py, PyArray2<f64>>> {
        self.check_env(i)?;
        Ok(agent_rows(py, self.inner.terminal_agents(i)))
    }

    /// The LiDAR bins of each env of `rows` at its pose now against the
    /// static scene alone (no other road user), (len(rows), n_bins): the
    /// observation's LiDAR stream with the traffic taken out.
    fn static_lidar<'py>(&mut self, py: Python<'py>, rows: Vec<usize>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let bins = self.inner.env(0).config().lidar.n_bins; // a batch has at least one env
        let a = PyArray2::zeros(py, [rows.len(), bins], false);
        {
            let mut w = a.readwrite();
            let s = w.as_slice_mut().expect("fresh array is contiguous");
            for (k, &i) in rows.iter().enumerate() {
                self.check_env(i)?;
                self.inner.static_lidar(i, &mut s[k * bins..(k + 1) * bins]).py_err()?;
            }
        }
        Ok(a)
    }

    /// State of every traffic light as seen by env i: 1 green, 2 yellow, 3 red.
    fn light_states(&self, i: usize) -> PyResult<Vec<u32>> {
        if i >= self.inner.n_envs() {
            return Err(errors::InputError::new_err(format!("env index {i} out of range ({} envs)", self.inner.n_envs())));
        }
        Ok(self.inner.env(i).light_states().into_iter().map(|s| match s {
            coral_sim::map::LightState::Green => 1,
            coral_sim::map::LightState::Yellow => 2,
            coral_sim::map::LightState::Red => 3,
        }).collect())
    }

    /// The current episode of env i as JSON.
    fn episode(&self, i: usize) -> PyResult<Option<String>> {
        if i >= self.inner.n_envs() {
            return Err(errors::InputError::new_err(format!("env index {i} out of range ({} envs)", self.inner.n_envs())));
        }
        Ok(self.inner.env(i).episode().map(|e| e.to_json()))
    }

    /// Sets the curriculum stage (JSON of the stage parameters) for all envs.
    fn set_stage(&mut self, py: Python<'_>, stage: &str) -> PyResult<()> {
        let st: StageParams = serde_json::from_str(stage)
            .map_err(|e| errors::to_py(coral_sim::SimError::Json { context: "stage parameters".into(), source: e }))?;
        let inner = &mut self.inner;
        py.detach(|| inner.set_stage(st)).py_err()
    }

    /// The reference autopilot's actions for the current state, (n_envs, 3);
    /// the same array is reused by every call.
    fn autopilot_actions<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let a = self.autopilot.bind(py).clone();
        {
            let mut w = a.readwrite();
            let out = w.as_slice_mut().map_err(|e| errors::InputError::new_err(e.to_string()))?;
            self.inner.autopilot_actions(&Default::default(), out).py_err()?;
        }
        Ok(a)
    }
}

/// (code, name) of each collision kind (the `collision_kind` quantity).
#[pyfunction]
fn collision_kinds() -> Vec<(u8, &'static str)> {
    coral_sim::env::CollisionKind::ALL.iter().map(|k| (*k as u8, k.name())).collect()
}

/// Called in a child process after `fork()`; see `coral/__init__.py`.
#[pyfunction]
fn _after_fork_in_child() {
    coral_sim::batch::note_fork_in_child();
}

/// Names of the built-in town presets (the default first).
#[pyfunction]
fn town_presets() -> Vec<&'static str> {
    coral_sim::town::PRESETS.to_vec()
}

/// Column names of the per-step quantity array.
#[pyfunction]
fn quantity_names() -> Vec<&'static str> {
    NAMES.to_vec()
}

/// The seed of stream `index` of `domain` (e.g. "train", "stage_eval")
/// under run seed `seed`: streams of different seeds, domains or indices are
/// unrelated.
#[pyfunction]
fn derive_seed(seed: u64, domain: &str, index: u64) -> u64 {
    coral_sim::batch::derive_seed(seed, domain, index)
}

/// Names of the semantic camera's classes, indexed by class id.
#[pyfunction]
fn camera_classes() -> Vec<&'static str> {
    CLASS_NAMES.to_vec()
}

/// Termination reason codes and names.
#[pyfunction]
fn termination_reasons() -> Vec<(u8, &'static str)> {
    TerminationReason::ALL.iter().map(|r| (*r as u8, r.name())).collect()
}

/// The observation layout for `n_lidar` bins and the optional values (the
/// env config's `observation` table): a list of field dicts (name, stream,
/// offset, count, scale, lo, hi, unit, doc).
#[pyfunction]
#[pyo3(signature = (n_lidar = 64, stop_line_distance = false))]
fn observation_layout<'py>(py: Python<'py>, n_lidar: usize, stop_line_distance: bool) -> PyResult<Bound<'py, PyList>> {
    let l = ObsLayout::with_options(n_lidar, ObsOptions { stop_line_distance });
    let out = PyList::empty(py);
    let mut offset = 0;
    for f in &l.fields {
        let d = PyDict::new(py);
        d.set_item("name", f.name)?;
        d.set_item("stream", f.stream.name())?;
        d.set_item("offset", offset)?;
        d.set_item("count", f.count)?;
        d.set_item("scale", f.scale)?;
        d.set_item("lo", f.lo)?;
        d.set_item("hi", f.hi)?;
        d.set_item("unit", f.unit)?;
        d.set_item("doc", f.doc)?;
        out.append(d)?;
        offset += f.count;
    }
    Ok(out)
}

/// The default environment configuration as JSON.
#[pyfunction]
fn default_config() -> String {
    serde_json::to_string_pretty(&EnvConfig::default()).expect("config serializes")
}

/// coral-traffic v1's traffic (`TrafficConfig::benchmark()`, the densities
/// the autopilot is checked in) as JSON: Python's
/// `coral.evaluation.autopilot.TRAFFIC_CHECK` is read from it.
#[pyfunction]
fn benchmark_traffic() -> String {
    serde_json::to_string(&coral_sim::traffic::TrafficConfig::benchmark()).expect("traffic config serializes")
}

/// Parses and checks an environment config (JSON) as `BatchEnv` would, so
/// that a tool can refuse a bad one before it writes anything.
#[pyfunction]
fn check_config(config: &str) -> PyResult<()> {
    EnvConfig::from_json(config).py_err()?;
    Ok(())
}

#[pymodule]
fn _sim(m: &Bound<'_, PyModule>) -> PyResult<()> {
    errors::register(m)?;
    m.add_class::<PyWorld>()?;
    m.add_class::<PyBatchEnv>()?;
    m.add_function(wrap_pyfunction!(town_presets, m)?)?;
    m.add_function(wrap_pyfunction!(quantity_names, m)?)?;
    m.add_function(wrap_pyfunction!(termination_reasons, m)?)?;
    m.add_function(wrap_pyfunction!(camera_classes, m)?)?;
    m.add_function(wrap_pyfunction!(observation_layout, m)?)?;
    m.add_function(wrap_pyfunction!(default_config, m)?)?;
    m.add_function(wrap_pyfunction!(check_config, m)?)?;
    m.add_function(wrap_pyfunction!(benchmark_traffic, m)?)?;
    m.add_function(wrap_pyfunction!(_after_fork_in_child, m)?)?;
    m.add_function(wrap_pyfunction!(derive_seed, m)?)?;
    m.add_function(wrap_pyfunction!(collision_kinds, m)?)?;
    m.add("DEFAULT_PRESET", coral_sim::town::DEFAULT_PRESET)?;
    m.add("N_QUANTITIES", N_QUANTITIES)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
