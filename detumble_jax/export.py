"""Export a checkpoint's policy as one self-contained file (ONNX or NumPy .npz) plus a sidecar.

  python -m detumble_jax.export [--checkpoint DIR] --format onnx|npz [--out FILE]
                                [--check-steps T]

The file holds the whole deterministic policy: the observation normaliser, the MLP and the
output mapping, float32. It maps the ENCODED 66-float observation (observe.observation:
rates as asinh(x / scale), see FILE.json) to the 20-float action in [-1, 1]:
  x = (obs - mean) / std
  logits = MLP(x)                   the run's activation after each layer but the last
  action = tanh(logits[..., :20])   network.distribution 'tanh_normal' (Brax's mode)
  action = clip(logits, -1, 1)      'normal': the mean, clipped as the env clips it
FILE.json documents the observation layout, units and encoding, the action layout and
units, the config values needed to use it, and the checkpoint it came from.

After writing, the file is run (onnxruntime, or load_npz_policy) on the observations of a
short replayed episode (the qualitative one: nominal target, +v_max and +w_max on every
axis) and compared with the checkpoint's NumPy MlpPolicy; the max abs difference is printed.

  load_onnx_policy(path)   obs (..., 66) -> action (..., 20), onnxruntime (picklable)
  load_npz_policy(path)    the same from an exported .npz, NumPy only
"""

import datetime
import json
import os
import pathlib
import subprocess
import sys

import numpy as np

from detumble_jax import cli, observe, rundir, task
from detumble_jax import policy as policy_lib

EXIT_BAD_INPUT = cli.EXIT_BAD_INPUT
DEFAULT_CHECKPOINT = rundir.SHIPPED_CHECKPOINT
FORMATS = ("onnx", "npz")
ONNX_OPSET = 17  # Sub, Div, MatMul, Add, Tanh, Clip, Slice: in every runtime since 2022
ONNX_IR_VERSION = 8  # the IR of opset 17, so older runtimes load the file
INPUT, OUTPUT = "obs", "action"
CHECK_STEPS = 199  # policy steps of the check episode: 200 observations
TOLERANCE = 1e-5  # max abs difference of the check (float32 arithmetic in another order)

# observe.py's Table I layout: (start, stop, name, description, frame, SI unit)
OBSERVATION = (
    (0, 3, "v_deb", "target CoM linear velocity estimate (servicer's tracking, noisy)", "base", "m/s"),
    (3, 6, "w_deb", "target angular velocity estimate (noisy)", "base", "rad/s"),
    (6, 9, "v_b", "base CoM linear velocity (IMU)", "base", "m/s"),
    (9, 12, "w_b", "base angular velocity (IMU)", "base", "rad/s"),
    (12, 15, "a_b", "base CoM linear acceleration: (v_b,world(t) - v_b,world(t - dt)) / dt, "
                    "dt the policy step, rotated into the base frame at t; 0 at the first step "
                    "(the base starts at rest)", "base", "m/s^2"),
    (15, 18, "alpha_b", "base angular acceleration, the same difference of w_b", "base", "rad/s^2"),
    (18, 32, "q", "arm joint positions", "joints", "rad"),
    (32, 46, "qdot", "arm joint velocities", "joints", "rad/s"),
    (46, 66, "a_prev", "the previous action as applied: this policy's last output clipped to "
                       "[-1, 1]; 0 at the first step", "action", "1"),
)
ACTION = (
    (0, 14, "dq", "arm joint deltas: servo targets q* = q + dq * action.dq_max (rad), the same "
                  "joint order as obs q", "joints", "1 (x dq_max rad)"),
    (14, 17, "force", "base force command (fx, fy, fz) at the base CoM", "base",
     "1 (x platform.f_max N after the filter)"),
    (17, 20, "torque", "base torque command (tx, ty, tz), reaction wheels", "base",
     "1 (x platform.tau_max N m after the filter)"),
)


class ExportError(ValueError):
  """Bad input, or an exported file that cannot be written or read."""


# --- the policy as arrays -----------------------------------------------------------------
def output_mapping(distribution):
  """The formula from the last layer's logits to the action, in words."""
  if distribution == "tanh_normal":
    return f"action = tanh(logits[..., :{policy_lib.ACTION_SIZE}])"
  return "action = clip(logits, -1, 1)"


def applied_action(mlp, obs):
  """The checkpoint's action as the env applies it: MlpPolicy's output clipped to [-1, 1]."""
  return np.clip(mlp(obs), -1.0, 1.0)


def policy_arrays(mlp):
  """The npz arrays of an MlpPolicy: normaliser, kernel_i and bias_i, activation, distribution."""
  arrays = {"mean": mlp.mean, "std": mlp.std, "n_layers": np.int64(len(mlp.layers)),
            "activation": np.str_(mlp.activation), "distribution": np.str_(mlp.distribution)}
  for i, (kernel, bias) in enumerate(mlp.layers):
    arrays[f"kernel_{i}"], arrays[f"bias_{i}"] = kernel, bias
  return arrays


# --- ONNX ----------------------------------------------------------------------------------
def _need(module, extra="export"):
  """An optional package, or ExportError with the install hint."""
  import importlib  # pylint: disable=import-outside-toplevel
  try:
    return importlib.import_module(module)
  except ImportError:
    raise ExportError(f"this needs the Python package {module} "
                      f"(pip install 'detumble_jax[{extra}]')") from None


def _activation_nodes(helper, name, x, out):
  """ONNX nodes computing jax.nn's `name` of tensor x into tensor out (policy.ACTIVATIONS)."""
  simple = {"tanh": "Tanh", "relu": "Relu", "sigmoid": "Sigmoid", "softplus": "Softplus"}
  if name in simple:
    return [helper.make_node(simple[name], [x], [out])]
  if name == "elu":
    return [helper.make_node("Elu", [x], [out], alpha=1.0)]
  if name == "leaky_relu":
    return [helper.make_node("LeakyRelu", [x], [out], alpha=0.01)]
  if name in ("swish", "silu"):  # x * sigmoid(x)
    return [helper.make_node("Sigmoid", [x], [f"{out}_sig"]),
            helper.make_node("Mul", [x, f"{out}_sig"], [out])]
  if name == "gelu":  # jax.nn.gelu(approximate=True): 0.5 x (1 + tanh(c (x + 0.044715 x^3)))
    n = lambda op, ins, tag: helper.make_node(op, ins, [f"{out}_{tag}"])
    return [n("Mul", [x, x], "x2"), n("Mul", [f"{out}_x2", x], "x3"),
            n("Mul", [f"{out}_x3", "gelu_k"], "kx3"), n("Add", [x, f"{out}_kx3"], "in"),
            n("Mul", [f"{out}_in", "gelu_c"], "cin"), n("Tanh", [f"{out}_cin"], "th"),
            n("Add", [f"{out}_th", "one"], "1th"), n("Mul", [f"{out}_1th", x], "x1th"),
            helper.make_node("Mul", [f"{out}_x1th", "half"], [out])]
  raise ExportError(f"activation {name!r} has no ONNX version")


def _constants(numpy_helper, mlp, nodes):
  """The graph's initializers that the nodes read: normaliser, layers, scalars."""
  f32 = lambda a: np.asarray(a, np.float32)
  named = {"mean": mlp.mean, "std": mlp.std, "clip_low": f32(-1.0), "clip_high": f32(1.0),
           "half": f32(0.5), "one": f32(1.0), "gelu_k": f32(0.044715),
           "gelu_c": f32(np.sqrt(2.0 / np.pi))}
  for i, (kernel, bias) in enumerate(mlp.layers):
    named[f"kernel_{i}"], named[f"bias_{i}"] = kernel, bias
  named.update(loc_start=np.array([0], np.int64),
               loc_stop=np.array([policy_lib.ACTION_SIZE], np.int64),
               loc_axis=np.array([-1], np.int64))
  used = {name for node in nodes for name in node.input}
  return [numpy_helper.from_array(v if v.dtype == np.int64 else f32(v), name=k)
          for k, v in named.items() if k in used]


def _nodes(helper, mlp):
  """Normaliser, Dense layers with the activation, output mapping: obs -> action."""
  nodes = [helper.make_node("Sub", [INPUT, "mean"], ["centred"]),
           helper.make_node("Div", ["centred", "std"], ["x0"])]
  x, last = "x0", len(mlp.layers) - 1
  for i in range(len(mlp.layers)):
    nodes += [helper.make_node("MatMul", [x, f"kernel_{i}"], [f"mm_{i}"]),
              helper.make_node("Add", [f"mm_{i}", f"bias_{i}"], [f"pre_{i}"])]
    x = f"pre_{i}"
    if i < last:
      nodes += _activation_nodes(helper, mlp.activation, x, f"x{i + 1}")
      x = f"x{i + 1}"
  if mlp.distribution == "tanh_normal":
    nodes += [helper.make_node("Slice", [x, "loc_start", "loc_stop", "loc_axis"], ["loc"]),
              helper.make_node("Tanh", ["loc"], [OUTPUT])]
  else:
    nodes.append(helper.make_node("Clip", [x, "clip_low", "clip_high"], [OUTPUT]))
  return nodes


def input_size(mlp) -> int:
  """The observation size an MlpPolicy takes (its first layer's input)."""
  return int(mlp.layers[0][0].shape[0])


def onnx_model(mlp, sidecar):
  """The ONNX ModelProto of an MlpPolicy; the sidecar's JSON rides along as metadata."""
  onnx = _need("onnx")
  from onnx import helper, numpy_helper  # pylint: disable=import-outside-toplevel
  f32 = onnx.TensorProto.FLOAT
  nodes = _nodes(helper, mlp)
  graph = helper.make_graph(
      nodes, "detumble_policy",
      [helper.make_tensor_value_info(INPUT, f32, ["batch", input_size(mlp)])],
      [helper.make_tensor_value_info(OUTPUT, f32, ["batch", policy_lib.ACTION_SIZE])],
      initializer=_constants(numpy_helper, mlp, nodes))
  model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", ONNX_OPSET)],
                            producer_name="detumble_jax.export", ir_version=ONNX_IR_VERSION,
                            doc_string=sidecar["policy"]["formula"])
  helper.set_model_props(model, {"detumble_jax": json.dumps(sidecar)})
  onnx.checker.check_model(model)
  return model


class OnnxPolicy:
  """An exported ONNX policy on onnxruntime: obs (..., 66) -> action (..., 20), float32.

  Pickles as its path (the session is opened again), so worker processes can receive it.
  """

  def __init__(self, path):
    self.path = str(path)
    self._open()

  def _open(self):
    ort = _need("onnxruntime")
    opts = ort.SessionOptions()
    # one thread: the replayer runs one small MLP per call, often in many processes at once
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    try:
      self.session = ort.InferenceSession(self.path, opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own types for missing and corrupt files
      raise ExportError(f"{self.path} is not a readable ONNX policy: "
                        f"{type(e).__name__}: {str(e).splitlines()[0][:200]}") from None
    props = self.session.get_modelmeta().custom_metadata_map
    try:
      self.metadata = json.loads(props.get("detumble_jax", "{}"))
    except json.JSONDecodeError:
      self.metadata = {}
    self.step = self.metadata.get("source", {}).get("checkpoint_step")
    self._check()

  def _check(self):
    """ExportError unless the graph takes `obs` (batch, n) and gives `action` (batch, 20);
    n (obs_size) is the graph's own input width (task.observation_size of its config)."""
    ins, outs = self.session.get_inputs(), self.session.get_outputs()
    names = ([i.name for i in ins], [o.name for o in outs])
    if names[0] != [INPUT] or OUTPUT not in names[1]:
      raise ExportError(f"{self.path} does not fit the policy's interface: its inputs are "
                        f"{names[0]} and outputs {names[1]}, not [{INPUT!r}] and {OUTPUT!r}")
    width = ins[0].shape[-1] if ins[0].shape else None
    self.obs_size = width if isinstance(width, int) and width > 0 else observe.OBS_SIZE
    try:
      out = self(np.zeros((1, self.obs_size), np.float32))
    except Exception as e:  # onnxruntime raises its own types for a graph that does not run
      raise ExportError(f"{self.path} does not run on a (1, {self.obs_size}) observation: "
                        f"{type(e).__name__}: {str(e).splitlines()[0][:200]}") from None
    fits(self.path, out, self.obs_size)

  def __call__(self, obs):
    x = np.asarray(obs, np.float32)
    flat = x.reshape(-1, x.shape[-1])
    out = self.session.run([OUTPUT], {INPUT: flat})[0]
    return out.reshape(x.shape[:-1] + (out.shape[-1],))

  def __getstate__(self):
    return {"path": self.path}

  def __setstate__(self, state):
    self.path = state["path"]
    self._open()


def load_onnx_policy(path):
  """The exported ONNX file at path as an obs (..., n) -> action (..., 20) callable (n: its
  obs_size)."""
  return OnnxPolicy(path)


# --- npz -----------------------------------------------------------------------------------
def fits(path, action, obs_size) -> None:
  """ExportError unless a policy's action for one observation (1, obs_size) is (1, 20) and
  finite."""
  action = np.asarray(action)
  if action.shape != (1, policy_lib.ACTION_SIZE) or not np.all(np.isfinite(action)):
    raise ExportError(f"{path} does not fit the policy's interface: a (1, {obs_size}) "
                      f"observation gives an action of shape {action.shape}"
                      f"{'' if np.all(np.isfinite(action)) else ' with non-finite entries'}, "
                      f"not (1, {policy_lib.ACTION_SIZE})")


def npz_arrays(path) -> dict:
  """The arrays of an exported .npz: ExportError (naming the file) for a file that is no
  npz policy, lacks an array, or holds arrays of the wrong sizes."""
  import zipfile  # pylint: disable=import-outside-toplevel
  if not zipfile.is_zipfile(path):
    raise ExportError(f"{path} is not an npz policy file (not a complete zip archive; "
                      "python -m detumble_jax.export --format npz writes one)")
  try:
    loaded = np.load(path, allow_pickle=False)
    if not isinstance(loaded, np.lib.npyio.NpzFile):
      raise ExportError(f"{path} is not an npz policy file: it holds one array (.npy)")
    with loaded as z:
      arrays = {k: z[k] for k in z.files}
  except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
    if isinstance(e, ExportError):
      raise
    raise ExportError(f"{path} is not an npz policy file: {cli.message(e)}") from None
  need = ["mean", "std", "n_layers", "activation", "distribution"]
  missing = [k for k in need if k not in arrays]
  if not missing:
    n = arrays["n_layers"]
    if n.shape != () or not np.issubdtype(n.dtype, np.integer) or int(n) < 1:
      raise ExportError(f"{path}: n_layers is {n!r}, not a positive integer")
    missing = [f"{k}_{i}" for i in range(int(n)) for k in ("kernel", "bias")
               if f"{k}_{i}" not in arrays]
  if missing:
    raise ExportError(f"{path} is not a complete npz policy: it has no array {missing[0]} "
                      f"(it has {', '.join(sorted(arrays))})")
  for key, known in (("activation", policy_lib.ACTIVATIONS),
                     ("distribution", policy_lib.DISTRIBUTIONS)):
    if str(arrays[key]) not in known:
      raise ExportError(f"{path}: {key} {str(arrays[key])!r} is unknown (known: "
                        f"{', '.join(sorted(known))})")
  if arrays["mean"].ndim != 1 or arrays["mean"].shape[0] < observe.OBS_SIZE:
    raise ExportError(f"{path}: mean has shape {arrays['mean'].shape}, not (n,) with n at "
                      f"least {observe.OBS_SIZE} (task.observation_size)")
  width = arrays["mean"].shape[0]  # the observation's size
  if arrays["std"].shape != (width,):
    raise ExportError(f"{path}: std has shape {arrays['std'].shape}, not ({width},)")
  for i in range(int(arrays["n_layers"])):
    kernel, bias = arrays[f"kernel_{i}"], arrays[f"bias_{i}"]
    if kernel.ndim != 2 or kernel.shape[0] != width or bias.shape != kernel.shape[1:]:
      raise ExportError(f"{path}: layer {i} has kernel {kernel.shape} and bias {bias.shape}, "
                        f"which do not take its {width} inputs")
    width = kernel.shape[1]
  return arrays


def load_npz_policy(path):
  """An exported .npz as an obs (..., n) -> action (..., 20) callable (n: its obs_size): NumPy
  only, float32.

  ExportError (one line, naming the file) for a file that does not fit (npz_arrays, fits)."""
  z = npz_arrays(path)
  mean, std, n = z["mean"], z["std"], int(z["n_layers"])
  layers = [(z[f"kernel_{i}"], z[f"bias_{i}"]) for i in range(n)]
  act, tanh_head = policy_lib.ACTIVATIONS[str(z["activation"])], str(z["distribution"]) == "tanh_normal"

  def policy(obs):
    x = (np.asarray(obs, np.float32) - mean) / std
    for i, (kernel, bias) in enumerate(layers):
      x = x @ kernel + bias
      x = act(x) if i < n - 1 else x
    return np.tanh(x[..., : x.shape[-1] // 2]) if tanh_head else np.clip(x, -1.0, 1.0)
  policy.obs_size = mean.shape[0]
  with np.errstate(all="ignore"):  # a non-finite action is refused by fits, not warned of
    fits(path, policy(np.zeros((1, policy.obs_size), np.float32)), policy.obs_size)
  return policy


# --- sidecar -------------------------------------------------------------------------------
def _entries(table, scales=None, encoded=None):
  """Layout rows as JSON objects; with per-entry scales and mask, each row's encoding."""
  rows = []
  for start, stop, name, what, frame, unit in table:
    row = {"slice": [start, stop], "name": name, "description": what, "frame": frame,
           "unit": unit}
    if encoded is not None:
      row["encoded"] = bool(encoded[start])
      row["scale"] = [float(s) for s in scales[start:stop]] if encoded[start] else None
    rows.append(row)
  return rows


def observation_doc(cfg):
  """The observation's layout, frames, units and the encoding the policy expects."""
  from detumble_jax import model as model_lib  # pylint: disable=import-outside-toplevel
  linear = cfg.observation.rate_encoding == "linear"
  scales = np.asarray(observe.rate_scales(cfg, np), np.float64)
  encoded = np.zeros(observe.OBS_SIZE, bool) if linear else np.asarray(observe.rate_mask(cfg, np))
  o = cfg.observation
  return {
      "size": task.observation_size(cfg), "dtype": "float32",
      "layout": (f"{o.history} frame(s) of {observe.OBS_SIZE} floats, the current one first "
                 "and then the earlier ones, newest first (at reset, copies of the first)"
                 + ("; then 12 floats of the momentum filter (task.estimate_entries: "
                    "(v_c, w_c) = (P / M, I_c^-1 L_c) and their 1-sigma, base frame, encoded "
                    "as the rates)" if o.estimator else "")),
      "entries": _entries(OBSERVATION, scales, encoded),
      "joint_order": list(model_lib.ARM_JOINTS),
      "base_frame": "the base body's frame (freejoint base_free): world vectors v are given as "
                    "R_base^T v, R_base the base-to-world rotation",
      "velocities": "at the bodies' centres of mass; the target estimate is the true world "
                    "velocity plus Gaussian noise (env.noise, 1-sigma per world axis) in "
                    "training, the servicer's own estimate in flight",
      "encoding": {
          "rate_encoding": cfg.observation.rate_encoding,
          "formula": ("obs[i] = raw[i] (linear: Table I's SI values)" if linear else
                      "obs[i] = asinh(raw[i] / scale[i]) where encoded[i], else obs[i] = raw[i]; "
                      "raw in the SI units above"),
          "inverse": "raw[i] = sinh(obs[i]) * scale[i] where encoded[i] (observe.decode_rates)",
          "encoded": [bool(e) for e in encoded],
          "scale": [float(s) for s in scales],
          "scale_rule": "target estimate: max(observation.v_scale / w_scale, noise.v_deb / "
                        "w_deb); base rates: v_scale, w_scale, a_scale, alpha_scale; qdot: "
                        "qdot_scale if observation.encode_qdot (observe.rate_scales)",
      },
      "sanitize": "non-finite entries are replaced by 0 before the policy (observe.sanitize)",
  }


def action_doc(cfg, policy_dt):
  """The action's layout, units and how the env turns it into servo targets and a wrench."""
  a, pf = cfg.action, cfg.platform
  return {
      "size": policy_lib.ACTION_SIZE, "dtype": "float32", "range": [-1.0, 1.0],
      "entries": _entries(ACTION),
      "joint_targets": f"q* = q + action[0:14] * dq_max, dq_max = {a.dq_max} rad per policy "
                       f"step; position servos track q*",
      "wrench_filter": f"u_t = clip(kappa * action[14:20] + (1 - kappa) * u_(t-1), -1, 1), "
                       f"kappa = {a.kappa}, u_0 = 0 (control.filter_wrench)",
      "wrench": f"force = u_t[0:3] * f_max N, f_max = {pf.f_max}; torque = u_t[3:6] * tau_max "
                f"N m, tau_max = {pf.tau_max}; base frame, at the base CoM",
      "rate_hz": 1.0 / policy_dt,
  }


def _config_values(cfg):
  """The env config groups a user of the exported policy needs."""
  keep = ("timing", "action", "platform", "observation", "noise", "termination")
  return {k: cfg[k].to_dict() for k in keep}


def _git_commit():
  """The checkout's commit, or None (no git, not a checkout)."""
  try:
    out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=rundir.PROJECT_ROOT, capture_output=True,
                         text=True, timeout=10, check=True)
  except (OSError, subprocess.SubprocessError):
    return None
  return out.stdout.strip() or None


def sidecar(mlp, cfg, checkpoint, fmt, file_name):
  """FILE.json's content: what the file computes, its inputs and outputs, and its source."""
  policy_dt = cfg.timing.physics_dt * cfg.timing.substeps
  sizes = [input_size(mlp)] + [int(k.shape[1]) for k, _ in mlp.layers]
  return {
      "format": fmt, "file": file_name,
      "policy": {
          "distribution": mlp.distribution, "activation": mlp.activation, "layer_sizes": sizes,
          "formula": ("x = (obs - mean) / std; logits = MLP(x), activation after every layer "
                      f"but the last; {output_mapping(mlp.distribution)}"),
          "input": {"name": INPUT, "shape": ["batch", input_size(mlp)], "dtype": "float32"},
          "output": {"name": OUTPUT, "shape": ["batch", policy_lib.ACTION_SIZE],
                     "dtype": "float32"},
          "rate_hz": 1.0 / policy_dt,
      },
      "observation": observation_doc(cfg),
      "action": action_doc(cfg, policy_dt),
      "config": _config_values(cfg),
      "source": {"checkpoint": rundir.recorded_path(checkpoint), "checkpoint_step": mlp.step,
                 "git_commit": _git_commit(),
                 "exported": datetime.datetime.now(datetime.timezone.utc).isoformat(
                     timespec="seconds")},
  }


# --- writing and checking ------------------------------------------------------------------
def _atomic_bytes(path, data):
  """data written to path through a temporary file beside it."""
  tmp = path.with_name(f".{path.name}.tmp")
  try:
    tmp.write_bytes(data)
    os.replace(tmp, path)
  finally:
    tmp.unlink(missing_ok=True)


def _npz_bytes(arrays):
  """An .npz of the arrays, in memory."""
  import io  # pylint: disable=import-outside-toplevel
  buf = io.BytesIO()
  np.savez(buf, **arrays)
  return buf.getvalue()


def sidecar_path(out) -> pathlib.Path:
  """FILE.json beside FILE."""
  out = pathlib.Path(out)
  return out.with_name(out.name + ".json")


def write_export(mlp, cfg, checkpoint, fmt, out):
  """Writes the policy file and its sidecar out.json; returns the sidecar path."""
  out = pathlib.Path(out)
  meta = sidecar(mlp, cfg, checkpoint, fmt, out.name)
  if fmt == "onnx":
    data = onnx_model(mlp, meta).SerializeToString()
  else:
    data = _npz_bytes({**policy_arrays(mlp), "metadata": np.str_(json.dumps(meta))})
  side = sidecar_path(out)
  _atomic_bytes(out, data)
  _atomic_bytes(side, (json.dumps(meta, indent=2) + "\n").encode())
  return side


def recorded_observations(cfg, mlp, steps=CHECK_STEPS, seed=0):
  """(steps + 1, 66) observations of the qualitative episode replayed with mlp."""
  from detumble_jax import replay  # pylint: disable=import-outside-toplevel
  rp = replay.Replayer(cfg)
  ini = rp.cfg.initial
  draw = rp.nominal(np.full(3, ini.v_max), np.full(3, ini.w_max))
  noise = np.random.default_rng(seed).standard_normal((steps + 1, 6))
  obs = replay.run_episode(rp, draw, mlp, noise, steps)["obs"]
  return obs[np.all(np.isfinite(obs), axis=1)]


def max_abs_difference(exported, mlp, obs):
  """max |exported(obs) - the checkpoint's applied action| over a batch of observations."""
  return float(np.max(np.abs(np.asarray(exported(obs), np.float64) - applied_action(mlp, obs))))


def load_exported(path, fmt):
  """The exported file as a callable."""
  return load_onnx_policy(path) if fmt == "onnx" else load_npz_policy(path)


# --- command line --------------------------------------------------------------------------
def parse_args(argv):
  """Command-line arguments."""
  p = cli.Parser(prog="python -m detumble_jax.export", description=__doc__.split("\n")[0])
  p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT),
                 help=f"run directory (config.json + checkpoints/); default {DEFAULT_CHECKPOINT}")
  p.add_argument("--format", required=True, choices=FORMATS)
  p.add_argument("--out", default=None,
                 help="output file (default <checkpoint name>-<step>.<format> here); "
                      "the sidecar is <out>.json")
  p.add_argument("--force", action="store_true",
                 help="write over an existing --out and sidecar (never over a run's own files)")
  p.add_argument("--check-steps", type=int, default=CHECK_STEPS,
                 help="policy steps of the replayed check episode (0: no check)")
  args = p.parse_args(argv)
  if args.check_steps < 0:
    raise ExportError(f"--check-steps must be >= 0, got {args.check_steps}")
  return args


def load_checkpoint(path):
  """(MlpPolicy, env config at level 1) of a run directory; CheckpointError on bad input."""
  from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
  path = pathlib.Path(path)
  if not path.is_dir():
    raise checkpoints.CheckpointError(f"checkpoint directory {path} does not exist")
  saved = checkpoints.read_config(path)
  if not isinstance(saved, dict) or not isinstance(saved.get("env"), dict):
    raise checkpoints.CheckpointError(f"{path / checkpoints.CONFIG_FILE} has no env section")
  mlp = checkpoints.load_policy(path)
  cfg = checkpoints.read_experiment(path).env
  cfg.curriculum.fixed_level = 1.0
  return mlp, cfg


def run_file(path):
  """The run (or best/) directory whose own file or folder path is, else None: config.json,
  checkpoints/, best/, metrics.jsonl, the training curve, the lock, the event files."""
  import fnmatch  # pylint: disable=import-outside-toplevel
  from detumble_jax import checkpoints, logging_tb  # pylint: disable=import-outside-toplevel
  full = pathlib.Path(path).resolve()
  owned = (*rundir.RUN_OUTPUTS, checkpoints.UNREADABLE_DIR, rundir.LOCK_FILE)
  for parent in full.parents:
    if (parent / checkpoints.CONFIG_FILE).is_file():
      first = full.relative_to(parent).parts[0]
      if first in owned or fnmatch.fnmatch(first, logging_tb.EVENT_FILES):
        return parent
  return None


def check_out(out: pathlib.Path, fmt: str, force: bool) -> None:
  """ExportError unless out and its sidecar can be written: a file name in an existing
  directory, no run's own file, and (without --force) no existing file."""
  if out.is_dir():
    raise ExportError(f"--out {out} is a directory: name the file to write, for example "
                      f"{out / ('policy.' + fmt)}")
  if not out.parent.is_dir():
    raise ExportError(f"--out {out}: directory {out.parent} does not exist")
  for path in (out, sidecar_path(out)):
    run = run_file(path)
    if run is not None:
      raise ExportError(f"--out {out}: {path} belongs to run {run} (export never writes a "
                        "run's own files); choose another name")
    if path.is_dir():
      raise ExportError(f"--out {out}: {path} is a directory")
    if path.exists() and not force:
      raise ExportError(f"--out {out}: {path} exists (--force writes over it)")


def check_steps_fit(cfg, steps: int) -> None:
  """cli.SizeError unless the check episode's records fit in memory."""
  from detumble_jax import episodes, replay  # pylint: disable=import-outside-toplevel
  rp = replay.Replayer(cfg)
  per_step = (cli.bytes_per_step(lambda t: replay.records(t, rp.model.nq, rp.model.nv, rp.obs_size))
              + cli.bytes_per_step(lambda t: episodes.qualitative_inputs(rp, 0, t)))
  cli.check_memory(f"--check-steps {steps}", float(per_step) * (steps + 1),
                   f"{per_step} bytes per policy step of the recorded episode")


def run(args):
  """Exports, then checks; returns the lines to print. Every check before the first write."""
  if args.out:
    check_out(pathlib.Path(args.out), args.format, args.force)
  mlp, cfg = load_checkpoint(args.checkpoint)
  name = pathlib.Path(args.checkpoint).resolve().name
  out = pathlib.Path(args.out or f"{name}-{mlp.step}.{args.format}")
  check_out(out, args.format, args.force)
  if args.check_steps:
    check_steps_fit(cfg, args.check_steps)
  side = write_export(mlp, cfg, pathlib.Path(args.checkpoint), args.format, out)
  lines = [f"wrote {out} ({out.stat().st_size / 1e3:.0f} kB) and {side}"]
  if args.check_steps:
    obs = recorded_observations(cfg, mlp, args.check_steps)
    diff = max_abs_difference(load_exported(out, args.format), mlp, obs)
    lines.append(f"max abs difference to the checkpoint's MlpPolicy: {diff:.3g} over "
                 f"{len(obs)} recorded observations (qualitative episode)")
    if not diff <= TOLERANCE:
      raise ExportError(f"{out} differs from the checkpoint by {diff:.3g} > {TOLERANCE:g}")
  return lines


def main(argv=None) -> int:
  """Entry point (cli.run_main): one 'error: ...' line and exit code 2 on bad input."""
  return cli.run_main(_main, argv)


def _main(argv) -> int:
  lines = run(parse_args(argv))
  print("\n".join(lines))
  return 0


if __name__ == "__main__":
  sys.exit(main())
