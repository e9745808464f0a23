"""Run an lcrl policy from its checkpoint with numpy alone.

A run's ``checkpoint.safetensors`` is self-describing: beside the weights, its metadata
holds a policy card (``policy.sizes``, ``policy.activations``, ``policy.inputs``,
``policy.outputs``, ``action.low``, ``action.high``, ``action.units``). This module parses
the safetensors file by hand (no ``safetensors`` or ``torch`` package needed) and runs the
policy network: ``actor.layers.<i>.weight`` (shape ``[outputs, inputs]``) and
``actor.layers.<i>.bias``, each layer followed by the card's activation.

Library use::

    from load_policy import load_policy
    policy = load_policy("runs/my-run/checkpoint.safetensors")
    a = policy.act(obs)          # the policy's output, in [-1, 1]
    g = policy.setting(obs)      # the setting it asks for, in policy.units (MV/m on CEBAF)

``obs`` is one input vector (``policy.inputs`` names its entries, in order) or a 2-d array
of them, one per row. ``setting`` is ``low + (clip(a, -1, 1) + 1) / 2 * (high - low)``.

Command line::

    python load_policy.py CHECKPOINT --obs-csv FILE [--out FILE] [--normalised]

reads the columns of FILE named by the card's inputs (``learner evaluate`` writes such a
file, ``evaluation.csv``), and writes one row per input row: its ``index`` column when the
file has one, then each output's setting (or, with ``--normalised``, the policy's output in
[-1, 1]), as CSV to stdout or to ``--out``. Exit status 2 for a file that is not a
checkpoint with a policy card, or a CSV without the inputs' columns (naming what is
missing).

The computation is float64 from the stored float32 weights.
"""

import argparse
import csv
import json
import struct
import sys

import numpy as np

# safetensors dtype names of the numpy types lcrl writes (it writes F32 only).
_DTYPES = {"F32": np.float32, "F64": np.float64, "F16": np.float16}

_ACTIVATIONS = {
    "identity": lambda x: x,
    "relu": lambda x: np.maximum(x, 0.0),
    "tanh": np.tanh,
}


class PolicyFileError(ValueError):
    """A file that is not a safetensors checkpoint with a usable policy card."""


def read_safetensors(path):
    """The tensors (name -> numpy array) and the string metadata of a safetensors file.

    The format: a little-endian u64 N, N bytes of JSON header (per tensor its dtype,
    shape and data_offsets into the data that follows; string metadata under
    ``__metadata__``), then the raw little-endian data.
    """
    with open(path, "rb") as f:
        raw = f.read()
    if len(raw) < 8:
        raise PolicyFileError(f"{path}: not a safetensors file (shorter than its header length)")
    (n,) = struct.unpack("<Q", raw[:8])
    if 8 + n > len(raw):
        raise PolicyFileError(f"{path}: not a safetensors file (header length {n} past the end)")
    try:
        header = json.loads(raw[8 : 8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PolicyFileError(f"{path}: not a safetensors file (header: {e})") from None
    data = raw[8 + n :]
    metadata = header.pop("__metadata__", None) or {}
    tensors = {}
    for name, info in header.items():
        dtype = _DTYPES.get(info.get("dtype"))
        if dtype is None:
            raise PolicyFileError(f"{path}: tensor {name}: dtype {info.get('dtype')} not supported")
        begin, end = info["data_offsets"]
        shape = tuple(info["shape"])
        values = np.frombuffer(data[begin:end], dtype=np.dtype(dtype).newbyteorder("<"))
        if values.size != int(np.prod(shape, dtype=np.int64)):
            raise PolicyFileError(f"{path}: tensor {name}: {values.size} values for shape {shape}")
        tensors[name] = values.reshape(shape)
    return tensors, metadata


class Policy:
    """A policy network with its card: ``act`` gives [-1, 1], ``setting`` physical units."""

    def __init__(self, layers, activations, inputs, outputs, low, high, units):
        self.layers = layers  # [(weight [out, in] float64, bias [out] float64)]
        self.activations = activations
        self.inputs = list(inputs)
        self.outputs = list(outputs)
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.units = units

    def act(self, obs):
        """The policy's output for one input vector (or a 2-d array, one per row)."""
        x = np.asarray(obs, dtype=np.float64)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        if x.shape[1] != len(self.inputs):
            raise ValueError(f"the policy reads {len(self.inputs)} inputs, got {x.shape[1]}")
        for (w, b), name in zip(self.layers, self.activations):
            x = _ACTIVATIONS[name](x @ w.T + b)
        return x[0] if single else x

    def setting(self, obs):
        """The setting the policy asks for, in ``self.units``: the card's scaling of ``act``."""
        a = np.clip(self.act(obs), -1.0, 1.0)
        return self.low + (a + 1.0) / 2.0 * (self.high - self.low)


def _card(metadata, key, path):
    if key not in metadata:
        raise PolicyFileError(
            f"{path}: no policy card (metadata key {key} missing): written by an lcrl older "
            "than self-describing checkpoints"
        )
    return metadata[key]


def load_policy(path):
    """The policy of an lcrl checkpoint (``checkpoint.safetensors``), from its card."""
    tensors, meta = read_safetensors(path)
    fmt = _card(meta, "lcrl.format", path)
    if fmt != "lcrl-policy/1":
        raise PolicyFileError(f"{path}: policy card format {fmt!r}; this loader reads 'lcrl-policy/1'")
    network = _card(meta, "policy.network", path)
    sizes = json.loads(_card(meta, "policy.sizes", path))
    activations = json.loads(_card(meta, "policy.activations", path))
    if len(activations) != len(sizes) - 1 or any(a not in _ACTIVATIONS for a in activations):
        raise PolicyFileError(f"{path}: policy.activations {activations} for sizes {sizes}")
    layers = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        w = tensors.get(f"{network}.layers.{i}.weight")
        b = tensors.get(f"{network}.layers.{i}.bias")
        if w is None or b is None:
            raise PolicyFileError(f"{path}: tensor {network}.layers.{i}.weight or .bias missing")
        if w.shape != (n_out, n_in) or b.shape != (n_out,):
            raise PolicyFileError(
                f"{path}: {network}.layers.{i}: shapes {w.shape}, {b.shape}; the card says "
                f"({n_out}, {n_in}), ({n_out},)"
            )
        layers.append((w.astype(np.float64), b.astype(np.float64)))
    inputs = json.loads(_card(meta, "policy.inputs", path))
    outputs = json.loads(_card(meta, "policy.outputs", path))
    low = json.loads(_card(meta, "action.low", path))
    high = json.loads(_card(meta, "action.high", path))
    if len(inputs) != sizes[0] or not (len(outputs) == len(low) == len(high) == sizes[-1]):
        raise PolicyFileError(f"{path}: the card's names and ranges do not match sizes {sizes}")
    return Policy(layers, activations, inputs, outputs, low, high, _card(meta, "action.units", path))


def _read_inputs(path, names):
    """The columns ``names`` of a CSV file as a float array, and its index column (or None)."""
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise ValueError(f"{path}: empty file, no header")
        missing = [n for n in names if n not in header]
        if missing:
            raise ValueError(f"{path}: no column {missing[0]!r} (the policy's inputs are {names})")
        cols = [header.index(n) for n in names]
        index_col = header.index("index") if "index" in header else None
        rows, index = [], []
        for line, rec in enumerate(reader, start=2):
            try:
                rows.append([float(rec[c]) for c in cols])
            except (ValueError, IndexError):
                raise ValueError(f"{path}: line {line}: not a number in the inputs' columns") from None
            if index_col is not None:
                index.append(rec[index_col])
    return np.array(rows, dtype=np.float64).reshape(len(rows), len(names)), (
        index if index_col is not None else None
    )


def main(argv=None):
    parser = argparse.ArgumentParser(
        description="Run an lcrl checkpoint's policy on the rows of a CSV file (numpy only)."
    )
    parser.add_argument("checkpoint", help="checkpoint.safetensors of a run")
    parser.add_argument("--obs-csv", required=True, metavar="FILE",
                        help="CSV with a column per policy input (e.g. evaluation.csv)")
    parser.add_argument("--out", metavar="FILE", help="write the CSV here instead of stdout")
    parser.add_argument("--normalised", action="store_true",
                        help="write the policy's output in [-1, 1] instead of physical units")
    args = parser.parse_args(argv)
    try:
        policy = load_policy(args.checkpoint)
        obs, index = _read_inputs(args.obs_csv, policy.inputs)
    except (OSError, ValueError) as e:
        print(f"load_policy: {e}", file=sys.stderr)
        return 2
    values = policy.act(obs) if args.normalised else policy.setting(obs)
    out = open(args.out, "w", newline="") if args.out else sys.stdout
    try:
        w = csv.writer(out, lineterminator="\n")
        w.writerow((["index"] if index is not None else []) + policy.outputs)
        for i, row in enumerate(np.atleast_2d(values)):
            # repr: the shortest string that reads back as the same float64.
            w.writerow(([index[i]] if index is not None else []) + [repr(float(x)) for x in row])
    finally:
        if args.out:
            out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
