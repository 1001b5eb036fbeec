"""The episode engine: blocks of the MJX env's episodes stepped together on C MuJoCo.

A block's episodes advance one policy step at a time, all together:
  the policy     one call on the (B, 66) observations (one batched MLP pass; a policy
                 with a state per episode, the flight baseline's filter, also on its
                 state rows: StateRows);
  the physics    one mujoco.batch.Batch call: every episode's substeps in C on a pool of
                 threads without the GIL, each episode its own simulation with its own
                 target mass, inertia and CoM (the draw's, as expanded model fields),
                 recording what each substep computed (the servo forces and rates of the
                 arm work, the contacts of the collision count);
  the rest       the policy step of task.py (begin, actuate, settle) on (B, ...) arrays,
                 one call per lane: it broadcasts over the leading axis (rows.Block
                 checks, and calls a function that does not once per episode).
A block is split in two lanes: while one lane's physics runs in C, the other's numpy runs;
in what waiting is left, a Side episode (eval's qualitative one) takes its steps.

Per episode this is replay.run_episode (the reference: one episode in one MjData), with the
same draws, noise and records: the physics is bit for bit the same (a Batch simulation is
an MjData state, warm start included), the arm work sums in another order, and the float32
policy rounds a row of a batch differently from a single observation (~1e-7 of an action).
Episode i draws its target and its observation noise from np.random.default_rng([seed, i]);
results do not depend on the number of threads (the blocks and lanes depend on the number
of episodes only).

An episode goes unstable as in run_episode: MuJoCo warned of a bad state (it resets the
state, and the batch stops that simulation), or task.settle finds it implausible. The step that went bad
keeps its action, wrench and a zero reward; its physics records are NaN.
"""

import collections
from concurrent import futures
import contextlib
import copy
import dataclasses
import sys
from typing import Callable, NamedTuple

import mujoco
from mujoco import batch as mj_batch
import numpy as np

from detumble_jax import (control, initial, metrics, model as model_lib, policy as policy_lib,
                          replay, rewards, rows, task)

BLOCK = 512  # most episodes stepped together: SUMMARY records of 750 steps ~65 MB
# The qualitative episode's noise stream; episode streams are [seed, i] with i < 2**32.
QUALITATIVE_STREAM = 2 ** 32
# What episodes.npz needs of each episode (metrics.episode_summary's inputs).
SUMMARY = ("v_deb", "w_deb", "v_base", "w_base", "wrench", "arm_work", "collisions",
           "reward", "unstable")
EVERYTHING = None  # keep= every record of replay.run_episode
SHARED = ("time",)  # records common to a block's episodes (no episode axis)


# --- conditions and inputs --------------------------------------------------------------------
def same_config(cfg):
  """The env config unchanged."""
  return cfg


def same_draw(draw, rng, nominal_inertia):  # pylint: disable=unused-argument
  """The target draw unchanged."""
  return draw


@dataclasses.dataclass(frozen=True)
class Condition:
  """What an off-nominal condition changes; the policy is not told.

  env(cfg) returns a changed copy of the env config (physics, sensors, actuators);
  target(draw, rng, nominal_inertia) the episode's target draw, from the episode's
  generator after its noise.
  """
  name: str = "nominal"
  env: Callable = same_config
  target: Callable = same_draw


NOMINAL = Condition()


class Inputs(NamedTuple):
  """What an episode draws: its target, the target estimate's (steps+1, 6) noise and the
  sensors' and actuators' task.FlightNormals (used where the config has them)."""
  draw: initial.TargetDraw
  noise: np.ndarray
  flight: task.FlightNormals


def episode_inputs(rp, seed, i, steps, nominal=False, condition=NOMINAL) -> Inputs:
  """Episode i's Inputs (the draw at level 1), from default_rng([seed, i]) in this order:
  the draw, the noise, the condition's target change, the flight normals."""
  rng = np.random.default_rng([seed, i])
  draw = rp.draw(rng.random(initial.N_UNIFORMS), level=1.0)
  if nominal:
    draw = rp.nominal(draw.v0, draw.w0)
  noise = rng.standard_normal((steps + 1, 6))
  draw = condition.target(draw, rng, rp.nominal_inertia)
  return Inputs(draw, noise, task.flight_normals(rng, steps))


def qualitative_inputs(rp, seed, steps) -> Inputs:
  """Section III-B's single episode: +v_max, +w_max on every axis, nominal target."""
  ini = rp.cfg.initial
  draw = rp.nominal(np.full(3, ini.v_max), np.full(3, ini.w_max))
  rng = np.random.default_rng([seed, QUALITATIVE_STREAM])
  noise = rng.standard_normal((steps + 1, 6))
  return Inputs(draw, noise, task.flight_normals(rng, steps))


def stacked_flight(inputs) -> task.FlightNormals:
  """The FlightNormals of a list of Inputs, with an episode axis."""
  return rows.stack([x.flight for x in inputs])


def block_ranges(n, size=BLOCK):
  """Episode index ranges covering 0..n-1, at most size long, as equal as possible."""
  k = -(-n // size)
  edges = [n * j // k for j in range(k + 1)]
  return [range(a, b) for a, b in zip(edges[:-1], edges[1:])]


# --- the policy on a block ------------------------------------------------------------------
def is_block_policy(policy) -> bool:
  """Whether policy maps (B, 66) observations to (B, 20) actions in one call."""
  return isinstance(policy, policy_lib.MlpPolicy) or bool(getattr(policy, "batched", False))


def block_policy(policy):
  """policy on (B, 66) observations: itself if it takes a block, else once per observation."""
  if is_block_policy(policy):
    return policy

  def each(obs):
    return np.stack([np.asarray(policy(o), np.float64) for o in obs])
  each.batched = True
  return each


def has_state_rows(policy) -> bool:
  """Whether a stateful policy also has its law as pure functions, initial_state() and
  step(obs, state) -> (action, state), that take a leading episode axis."""
  return all(callable(getattr(policy, name, None)) for name in ("initial_state", "step"))


class StateRows:
  """A pure stateful policy on a lane of n episodes: one state row per episode, the lane's
  running rows stepped in one call (rows.Block: per row unless the step broadcasts)."""

  def __init__(self, policy, n):
    self.state = rows.stack([policy.initial_state()] * n)
    self.step = rows.Block(policy.step)

  def __call__(self, obs, ix):
    action, state = self.step(obs, rows.row(self.state, ix))
    rows.put(self.state, ix, state)
    return np.asarray(action, np.float64)


def lane_policy(policy, n):
  """policy for a lane of n episodes: (obs (L, 66), lane rows (L,)) -> (L, 20) actions. A
  stateful policy runs on state rows (StateRows) where it has pure functions, else as one
  fresh copy per episode, each on its own row; any other on the block (block_policy)."""
  if replay.is_stateful(policy):
    if has_state_rows(policy):
      return StateRows(policy, n)
    copies = [copy.deepcopy(policy) for _ in range(n)]
    for c in copies:
      c.reset()
    return lambda obs, rows_: np.stack([np.asarray(copies[i](o), np.float64)
                                        for i, o in zip(rows_, obs)])
  block = block_policy(policy)
  return lambda obs, rows_: block(obs)


# --- physics ------------------------------------------------------------------------------
STATE = mujoco.mjtState.mjSTATE_INTEGRATION  # a simulation's whole state, warm start included
# What a physics call records after each substep: the state's rates, and the servo forces
# and the contact count MuJoCo computed in that substep from the state it started from.
RECORD = ("qpos", "qvel", "actuator_force", "ncon")


class Physics:
  """C MuJoCo for blocks: mujoco.batch.Batch, one simulation per episode, the target's
  mass, inertia and CoM per simulation (expanded fields of one shared model).

  A Batch simulation is a state row loaded into an MjData for each call, so the physics is
  bit for bit that of one MjData per episode (replay.run_episode), at any thread count.
  Expanded fields, not a model per episode: a model's 60 kB for each of hundreds of
  episodes pass through the cache on every call, and cost the physics about 15%.
  """

  def __init__(self, rp, threads):
    self.rp = rp
    self.threads = max(1, int(threads))
    self.substeps, self.dt = rp.cfg.timing.substeps, rp.cfg.timing.physics_dt
    self.model = copy.copy(rp.model)  # one episode's model at a time (model_of)
    self.scratch = mujoco.MjData(rp.model)
    self._batches = {}

  def batch(self, n, name="block"):
    """The Batch of n simulations under name (threads including the caller's), its state
    bound and replay.TARGET_FIELDS expanded."""
    if (name, n) not in self._batches:
      b = mj_batch.Batch(self.rp.model, n, nthread=self.threads)
      b.bind("qpos"), b.bind("qvel")  # registered here: calls run in another thread
      for field in replay.TARGET_FIELDS:
        b.expand(field)
      self._batches[name, n] = b
    return self._batches[name, n]

  def model_of(self, batch, b):
    """The model of episode b of the block (the shared scratch model, overwritten)."""
    for name in replay.TARGET_FIELDS:
      getattr(self.model, name)[:] = batch.expand(name)[b]
    return self.model

  def start(self, batch, draws):
    """Loads a block's draws: each episode's target (set_target, into the batch's expanded
    fields) and initial state. Returns the momenta p0, L0 (B, 3) and total masses (B,)."""
    rp, m, d, n = self.rp, self.model, self.scratch, len(draws)
    fields = {name: batch.expand(name) for name in replay.TARGET_FIELDS}
    p0, l0, mass = np.empty((n, 3)), np.empty((n, 3)), np.empty(n)
    for b, draw in enumerate(draws):
      replay.set_target(m, rp.idx, rp.nominal_ipos, draw)
      for name, values in fields.items():
        values[b] = getattr(m, name)
      replay.initial_data(m, d, rp.scene, draw)
      p0[b], l0[b] = replay.momentum(m, d)
      mass[b] = m.body_subtreemass[0]
      mujoco.mj_getState(m, d, batch.state[b], STATE)
    return p0, l0, mass

  def outputs(self, n):
    """Record buffers for a call of up to n simulations, (n, substeps, ...)."""
    m = self.rp.model
    sizes = {"qpos": (m.nq,), "qvel": (m.nv,), "actuator_force": (m.nu,), "ncon": ()}
    return {k: np.empty((n, self.substeps) + sizes[k], np.int32 if k == "ncon" else np.float64)
            for k in RECORD}

  def step(self, batch, ids, ctrl, out):
    """One policy step of simulations ids under controls (L, nu) held for the substeps;
    fills out (RECORD) and returns (L,) True where MuJoCo warned (a bad state: it reset
    the state, and the batch stopped that simulation)."""
    before = batch.warning[ids, :, 1].copy()  # the counts of each mjtWarning
    batch.rollout(self.substeps, control=ctrl[:, None, :], record=RECORD, ids=ids,
                  out={k: v[:len(ids)] for k, v in out.items()})
    return (batch.warning[ids, :, 1] > before).any(axis=-1)

  def momentum(self, batch, b):
    """replay.momentum of episode b of the block at its state."""
    m = self.model_of(batch, b)
    mujoco.mj_setState(m, self.scratch, batch.state[b], STATE)
    return replay.momentum(m, self.scratch)

  def pairs_in_penetration(self, batch, b, qpos):
    """model.colliding_pairs_cpu of episode b at qpos (its contacts computed afresh)."""
    m, d = self.model_of(batch, b), self.scratch
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    mujoco.mj_collision(m, d)
    return model_lib.colliding_pairs_cpu(m, d)


def arm_work(qvel_before, got, idx, dt):
  """(L,) sum over the substeps of sum_j |tau_j qdot_j| dt (J), the rates and servo forces
  of each substep those of the state it started from (got: Physics.step's records)."""
  arm = idx.arm_qvel
  qdot = np.concatenate([qvel_before[:, None, arm], got["qvel"][:, :-1, arm]], axis=1)
  tau = got["actuator_force"][:, :, idx.servo_actuators]
  return np.sum(np.abs(tau) * np.abs(qdot), axis=(-2, -1)) * dt


# --- the shared array functions on blocks ----------------------------------------------------
class Shared:
  """The policy step's functions (task.py) of one env config, each on a block (rows.Block)."""

  def __init__(self, rp):
    cfg, scene = rp.cfg, rp.scene
    self.kinematics = rows.Block(lambda qpos, qvel, com: task.kinematics(scene, qpos, qvel, com))
    self.begin = rows.Block(lambda kin, normals, episode: task.begin(scene, kin, normals,
                                                                     episode, cfg))
    # (ctrl, the unit wrench acting, Carry)
    self.actuate = rows.Block(lambda q, a, carry: task.actuate(scene, q, a, carry, cfg))
    self.settle = rows.Block(lambda kin, tau, n, qpos, qvel, a, applied, carry, normals, bad: (
        task.settle(scene, kin, tau, n, qpos, qvel, a, applied, carry, normals, cfg, bad)))


# --- records ------------------------------------------------------------------------------
def block_records(n, steps, nq, nv, keep, obs_size):
  """NaN-filled records of n episodes (replay.records with an episode axis): those in keep,
  and unstable."""
  one = replay.records(steps, nq, nv, obs_size)
  return {k: np.repeat(v[None], n, axis=0) for k, v in one.items()
          if keep is EVERYTHING or k in keep or k == "unstable"}


def store(rec, ids, k, values):
  """Row k (time or step) of the records of episodes ids, those kept (name -> (L, ...))."""
  for name, v in values.items():
    if name in rec:
      rec[name][ids, k] = v


def state_values(qpos, qvel, kin, obs):
  """The state records of one time."""
  return {"v_deb": kin.v_deb, "w_deb": kin.w_deb, "v_base": kin.v_base, "w_base": kin.w_base,
          "qpos": qpos, "qvel": qvel, "joint_velocity": kin.qdot, "obs": obs}


# --- lanes: episodes stepping together ----------------------------------------------------------
LANES = 2  # lanes of a block: one's physics runs in C while another's numpy runs here


class Lane:
  """Episodes of a block that take their policy steps together: ids are their simulations
  in the block's Batch and their rows in its records. act(k) prepares step k's physics,
  settle(k) takes its result."""

  def __init__(self, engine, batch, ids, noise, flight, com, policy, rec):
    phys, fn, rp = engine.physics, engine.shared, engine.rp
    self.phys, self.fn, self.rp, self.batch, self.rec = phys, fn, rp, batch, rec
    self.ids, self.noise, self.flight, self.com = ids, noise, flight, com
    n, self.steps = len(ids), noise.shape[1] - 1
    self.policy = lane_policy(policy, n)
    qpos, qvel = self._state(ids)
    kin = fn.kinematics(qpos, qvel, com)
    # the carried state (task.Carry) of each episode: one row per episode
    self.obs, self.carry = fn.begin(kin, task.step_normals(noise, flight, 0),
                                    task.episode_normals(flight))
    store(rec, ids, 0, state_values(qpos, qvel, kin, self.obs))
    self.done = np.full(n, self.steps)
    self.live = np.arange(n)  # lane-local indices of the running episodes
    self.out = phys.outputs(n)
    self.warned = None  # the last step's verdict of Physics.step
    self.pending = None  # step k's action, controls, acting wrench, Carry and starting rates

  def __len__(self):
    return len(self.ids)

  @property
  def running(self) -> bool:
    return self.live.size > 0

  def _state(self, ids):
    """(qpos, qvel) of Batch simulations ids (copies)."""
    return self.batch.bind("qpos")[ids], self.batch.bind("qvel")[ids]

  def act(self, k):
    """The policy and the controls of step k: the arguments of Physics.step."""
    live = self.live
    qpos, qvel = self._state(self.ids[live])
    action = np.asarray(self.policy(self.obs[live], live), np.float64)
    ctrl, applied, carry = self.fn.actuate(qpos[:, self.rp.idx.arm_qpos], action,
                                           rows.row(self.carry, live))
    self.pending = (action, ctrl, applied, carry, qpos, qvel)
    return self.batch, self.ids[live], ctrl, self.out

  def settle(self, k):
    """Step k's physics done: task.settle (reward, unstable check, observation), records."""
    phys, fn, live = self.phys, self.fn, self.live
    action, ctrl, applied, carry, qpos_before, qvel_before = self.pending
    ids = self.ids[live]
    got = {name: v[:len(live)] for name, v in self.out.items()}
    sim_bad = self.warned
    qpos, qvel = self._state(ids)
    kin = fn.kinematics(qpos, qvel, self.com[live])
    tau = got["actuator_force"][:, -1, self.rp.idx.servo_actuators]
    n_col = self._collisions(ids, got, qpos_before)
    normals = task.Normals(self.noise[live, k + 1], self.flight.sensor_steps[live, k + 1])
    out = fn.settle(kin, tau, n_col, qpos, qvel, action, applied, carry, normals, sim_bad)
    physical = {"joint_torque": tau, "collisions": n_col,
                "arm_work": arm_work(qvel_before, got, self.rp.idx, phys.dt),
                "reward_terms": np.stack([out.terms[t] for t in rewards.TERMS], axis=-1)}
    if sim_bad.any():
      for v in physical.values():  # MuJoCo reset these episodes' state: no physics to record
        v[sim_bad] = np.nan
    store(self.rec, ids, k, {"action": action, "wrench": ctrl[:, control.N_JOINTS:],
                             "reward": out.reward, **physical})
    state, kept = state_values(qpos, qvel, kin, out.obs), ids
    if sim_bad.any():  # no state after a reset
      ok = ~sim_bad
      state, kept = {name: v[ok] for name, v in state.items()}, ids[ok]
    store(self.rec, kept, k + 1, state)
    self.obs[live] = out.obs
    rows.put(self.carry, live, out.carry)
    bad = out.bad
    if bad.any():
      self.rec["unstable"][ids[bad], k] = True
      self.done[live[bad]] = k + 1
      self.live = live[~bad]

  def _collisions(self, ids, got, qpos_before):
    """(L,) pairs in penetration in the step's last substep: where MuJoCo found contacts
    there, counted afresh at the state that substep started from."""
    n_col = np.zeros(len(ids))
    start = got["qpos"][:, -2] if self.phys.substeps > 1 else qpos_before
    for i in np.flatnonzero(got["ncon"][:, -1] > 0):
      n_col[i] = self.phys.pairs_in_penetration(self.batch, ids[i], start[i])
    return n_col


def advance(lanes, steps, submit, bar=None, side=None):
  """Every lane through its steps, one physics step in flight at a time: while one lane's
  physics runs (submit returns its future), the next lane acts or settles here, and then
  steps the Side episode side until the physics is done."""
  queue = collections.deque((lane, 0) for lane in lanes)
  running = None  # (lane, step, future)
  while queue or running:
    lane, k = queue.popleft() if queue else (None, None)
    args = lane.act(k) if lane is not None else None
    finished, running = running, None
    if finished is not None:  # one physics call at a time: a Batch serves one caller
      while side is not None and not finished[2].done() and side.step():
        pass
      finished[0].warned = finished[2].result()
    if args is not None:
      running = (lane, k, submit(args))
    if finished is not None:
      done_lane, done_k, _ = finished
      done_lane.settle(done_k)
      if bar is not None:
        bar.update(len(done_lane) * (1 if done_lane.running else steps - done_k))
      if done_lane.running and done_k + 1 < steps:
        queue.append((done_lane, done_k + 1))


def _called(fn, args):
  """A finished future of fn(*args) (the single-threaded engine)."""
  f = futures.Future()
  f.set_result(fn(*args))
  return f


# --- the engine -------------------------------------------------------------------------------
class Engine:
  """The replayer of one env config for blocks of episodes; a context manager (its threads)."""

  def __init__(self, cfg, threads=1):
    self.cfg = cfg
    self.rp = replay.Replayer(cfg)
    self.physics = Physics(self.rp, threads)
    self.shared = Shared(self.rp)
    # one thread calls the physics, so that numpy runs here meanwhile (threads > 1)
    self._caller = futures.ThreadPoolExecutor(1) if self.physics.threads > 1 else None

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()

  def close(self):
    if self._caller is not None:
      self._caller.shutdown()

  def _submit(self, args):
    if self._caller is None:
      return _called(self.physics.step, args)
    return self._caller.submit(self.physics.step, *args)

  def block(self, draws, noise, make_policy, keep=SUMMARY, bar=None, flight=None, side=None):
    """Episodes of the given draws, (B, T+1, 6) noise and FlightNormals with an episode axis
    (None: task.zero_flight_normals): their records with an episode axis (those in keep,
    plus the scalars of replay.run_episode).

    make_policy() gives one lane's policy; a list of k of them runs k equal groups of
    consecutive rows, group j under make_policy[j]().  side: a Side episode to step while
    this thread waits for the block's physics.
    """
    with replay.quiet_warnings():
      run = _BlockRun(self, draws, noise, make_policy, keep, flight, "block")
      advance(run.lanes, run.steps, self._submit, bar, side)
      return run.finish()

  def side(self, draw, noise, policy, keep=EVERYTHING, flight=None):
    """A Side: the episode of one draw (noise (T+1, 6), FlightNormals or None) to step in
    another block's waits; its records are those of one()."""
    flight = None if flight is None else rows.stack([flight])
    return Side(self._stepped([draw], np.asarray(noise)[None], lambda: policy, keep, flight))

  def _stepped(self, draws, noise, make_policy, keep, flight):
    """block() one policy step at a time, its physics on this thread: a generator that
    yields after each step and returns episode 0's records."""
    run = _BlockRun(self, draws, noise, make_policy, keep, flight, "side")
    for k in range(run.steps):
      lanes = [lane for lane in run.lanes if lane.running]
      if not lanes:
        break
      for lane in lanes:
        lane.warned = self.physics.step(*lane.act(k))
        lane.settle(k)
      yield
    return episode(run.finish(), 0)


class _BlockRun:
  """One block's episodes on the engine: their records, lanes and loaded simulations (the
  Batch of its n episodes under name); finish() completes the records once they ran. Made
  and finished within replay.quiet_warnings (Engine.block, Side.step)."""

  def __init__(self, engine, draws, noise, make_policy, keep, flight, name):
    makers = list(make_policy) if isinstance(make_policy, (list, tuple)) else [make_policy]
    noise = np.asarray(noise, np.float64)
    n, steps = len(draws), noise.shape[1] - 1
    if noise.shape != (n, steps + 1, 6):
      raise ValueError(f"noise has shape {noise.shape}, expected {(n, steps + 1, 6)}")
    if flight is None:
      flight = rows.stack([task.zero_flight_normals(steps)] * n)
    rp, phys = engine.rp, engine.physics
    self.rp, self.phys, self.draws, self.steps = rp, phys, draws, steps
    self.rec = block_records(n, steps, rp.model.nq, rp.model.nv, keep, rp.obs_size)
    com = self.stacked("com")  # the draws' CoM offsets (m, target frame)
    # lanes depend on n and the groups only: a row's float32 policy output depends on its batch
    per_group = max(1, LANES // len(makers))
    split = [(make, ix) for make, group in zip(makers, np.array_split(np.arange(n), len(makers)))
             for ix in np.array_split(group, min(per_group, len(group))) if len(ix)]
    self.batch = phys.batch(n, name)
    self.p0, self.l0, self.mass = phys.start(self.batch, draws)
    self.lanes = [Lane(engine, self.batch, ix, noise[ix], rows.row(flight, ix), com[ix],
                       make(), self.rec) for make, ix in split]

  def stacked(self, name):
    """(B, ...) float64 array of the draws' field name."""
    return np.stack([np.asarray(getattr(d, name), np.float64) for d in self.draws])

  def finish(self):
    """The block's records, final momenta and draws added."""
    rec, n, phys = self.rec, len(self.draws), self.phys
    stable = ~rec["unstable"].any(axis=1)
    p1, l1 = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    for b in np.flatnonzero(stable):
      p1[b], l1[b] = phys.momentum(self.batch, b)
    if "reward_terms" in rec:
      rec.update({f"reward/{t}": rec["reward_terms"][..., i] for i, t in enumerate(rewards.TERMS)})
    rec.update(
        time=np.arange(self.steps + 1) * self.rp.policy_dt,
        steps=np.concatenate([x.done for x in self.lanes]),
        mass_total=self.mass, p0=self.p0, L0=self.l0, p_final=p1, L_final=l1,
        v_com_final=p1 / self.mass[:, None], v0=self.stacked("v0"), w0=self.stacked("w0"),
        target_mass=self.stacked("mass"), target_inertia=self.stacked("inertia"),
        target_com=self.stacked("com"))
    return rec


class Side:
  """An episode stepped on the caller's thread one policy step at a time (Engine.side), in
  the moments advance() waits for a block's physics: work for a thread that would be idle."""

  def __init__(self, steps):
    self._steps, self._result, self.done = steps, None, False

  def step(self) -> bool:
    """One policy step; False once the episode is done (its records: result())."""
    if not self.done:
      with replay.quiet_warnings():
        try:
          next(self._steps)
        except StopIteration as stop:
          self._result, self.done = stop.value, True
    return not self.done

  def result(self):
    """The episode's records, its remaining steps run first."""
    while self.step():
      pass
    return self._result


# --- per-episode views and summaries -------------------------------------------------------
def episode(rec, b):
  """Episode b of a block's records, as replay.run_episode returns one."""
  return {k: (v if k in SHARED else v[b]) for k, v in rec.items()}


def summary_row(ep, policy_dt):
  """One episode's row of episodes.npz: metrics.episode_summary, the draw, p0 and L0."""
  s = metrics.episode_summary(ep, policy_dt)
  s.update(v0=ep["v0"], w0=ep["w0"], target_mass=ep["target_mass"],
           target_inertia=ep["target_inertia"], target_com=ep["target_com"],
           p0_vec=ep["p0"], L0_vec=ep["L0"])
  return s


def columns(summaries, norms):
  """Per-episode summaries and (N, T+1, 4) residual norms -> episodes.npz arrays."""
  cols = metrics.stack(summaries)
  cols["norms"] = np.asarray(norms, np.float32)
  cols["index"] = np.arange(len(summaries))
  return cols


def progress(episodes, steps, enabled=True):
  """A tqdm bar of episodes, advanced by policy steps (stderr; silent when not a terminal)."""
  from tqdm import tqdm  # pylint: disable=import-outside-toplevel
  return tqdm(total=episodes * steps, unit="ep", unit_scale=1.0 / steps, desc="episodes",
              file=sys.stderr, disable=None if enabled else True, smoothing=0.05,
              bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} [{elapsed}<{remaining}, {rate_fmt}]")


def run(engine, make_policy, episodes, seed, steps, nominal=False, condition=NOMINAL,
        keep=SUMMARY, block=BLOCK, bar=None, show_progress=True):
  """Episodes 0..episodes-1 of the protocol in blocks: yields (episode indices, records).

  make_policy() gives a fresh policy for each lane of each block (a policy that counts its
  calls then counts policy steps). bar: a progress bar to advance (else one of its own).
  """
  own = progress(episodes, steps, show_progress) if bar is None else contextlib.nullcontext(bar)
  with own as bar_:
    for ix in block_ranges(episodes, block):
      inputs = [episode_inputs(engine.rp, seed, i, steps, nominal, condition) for i in ix]
      draws, noise = [x.draw for x in inputs], np.stack([x.noise for x in inputs])
      yield ix, engine.block(draws, noise, make_policy, keep, bar_, stacked_flight(inputs))


def compare(engine, makers, episodes, seed, steps, nominal=False, condition=NOMINAL,
            block=BLOCK, bar=None, show_progress=True, side=None):
  """episodes.npz's arrays of the protocol's episodes 0..episodes-1 under each policy of
  makers ({name: make_policy}), the same draws for each: {name: arrays}. The policies share
  blocks (rows in groups), so that one's physics runs while another's numpy does; side: a
  Side episode stepped in the blocks' waits."""
  names, k = list(makers), len(makers)
  table = {name: ([], []) for name in names}  # summaries, norms
  own = progress(k * episodes, steps, show_progress) if bar is None else contextlib.nullcontext(bar)
  with own as bar_:
    for ix in block_ranges(episodes, max(1, block // k)):
      inputs = [episode_inputs(engine.rp, seed, i, steps, nominal, condition) for i in ix] * k
      draws, noise = [x.draw for x in inputs], np.stack([x.noise for x in inputs])
      rec = engine.block(draws, noise, [makers[m] for m in names], SUMMARY, bar_,
                         stacked_flight(inputs), side)
      for j, name in enumerate(names):
        for b in range(j * len(ix), (j + 1) * len(ix)):
          ep = episode(rec, b)
          table[name][0].append(summary_row(ep, engine.rp.policy_dt))
          table[name][1].append(metrics.residual_norms(ep))
  return {name: columns(*table[name]) for name in names}


def protocol(engine, make_policy, episodes, seed, steps, nominal=False, condition=NOMINAL,
             block=BLOCK, bar=None, show_progress=True, side=None):
  """episodes.npz's arrays of the protocol's episodes 0..episodes-1 under one policy."""
  return compare(engine, {"policy": make_policy}, episodes, seed, steps, nominal, condition,
                 block, bar, show_progress, side)["policy"]


def one(engine, draw, noise, policy, keep=EVERYTHING, flight=None):
  """A single episode's records (by default every one of replay.run_episode); flight its
  FlightNormals (None: zeros)."""
  return engine.side(draw, noise, policy, keep, flight).result()
