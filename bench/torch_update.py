#!/usr/bin/env python3
"""The learner update of `cargo bench -p lcrl-learner --bench update`, in PyTorch, on one thread.

Optional and not part of CI (PyTorch is a large install). Usage:

    python3 -m venv .venv-torch && .venv-torch/bin/pip install torch
    .venv-torch/bin/python bench/torch_update.py          # prints ms per update, 1 thread
    .venv-torch/bin/python bench/torch_update.py --threads 2
    cargo bench -p lcrl-learner --bench update             # the agents' own update in lcrl

Run both in one session on an otherwise idle machine and compare the ms columns.

One update is the one learner/benches/update.rs times (with policy_delay 1): twin critics Q1, Q2 on [s, a] (forward,
MSE against y = r, backward, Adam), for lc-td3 also the surrogate O(s, a) -> E, then the
actor step through Q1 (and O for lc-td3: beta * C(O)), Adam, and Polyak averaging of the
targets. Batch 256, hidden 256-256, state and action dimension n.
"""
import argparse
import copy
import time

import torch
from torch import nn

BATCH, HIDDEN, DIMS, TAU, BETA = 256, 256, (8, 16, 32, 197), 0.005, 20.0


def mlp(inputs, outputs, out_act=None):
    layers = [nn.Linear(inputs, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(),
              nn.Linear(HIDDEN, outputs)]
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


def make(n, surrogate):
    nets = {
        "actor": mlp(n, n, nn.Tanh()),
        "q1": mlp(2 * n, 1),
        "q2": mlp(2 * n, 1),
    }
    if surrogate:
        nets["surrogate"] = mlp(2 * n, 1)
    targets = {k: copy.deepcopy(nets[k]) for k in ("actor", "q1", "q2")}
    opts = {k: torch.optim.Adam(v.parameters(), lr=3e-4) for k, v in nets.items()}
    return nets, targets, opts


def update(nets, targets, opts, s, a, r, e, lo, hi):
    sa = torch.cat([s, a], 1)
    for k in ("q1", "q2"):
        loss = ((nets[k](sa) - r) ** 2).mean()
        opts[k].zero_grad(set_to_none=True)
        loss.backward()
        opts[k].step()
    if "surrogate" in nets:
        loss = ((nets["surrogate"](sa) - e) ** 2).mean()
        opts["surrogate"].zero_grad(set_to_none=True)
        loss.backward()
        opts["surrogate"].step()
    pi = nets["actor"](s)
    spi = torch.cat([s, pi], 1)
    objective = nets["q1"](spi)
    if "surrogate" in nets:
        o = nets["surrogate"](spi)
        objective = objective - BETA * 5.0 * (torch.relu(o - hi) + torch.relu(lo - o))
    loss = -objective.mean()
    opts["actor"].zero_grad(set_to_none=True)
    loss.backward()
    opts["actor"].step()
    with torch.no_grad():
        for k, t in targets.items():
            for tp, p in zip(t.parameters(), nets[k].parameters()):
                tp.lerp_(p, TAU)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="intra-op threads (default 1)")
    torch.set_num_threads(parser.parse_args().threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print("| dim | agent | ms/update |")
    print("|---|---|---|")
    for n in DIMS:
        for surrogate in (False, True):
            torch.manual_seed(0)
            nets, targets, opts = make(n, surrogate)
            s = torch.rand(BATCH, n) * 2 - 1
            a = torch.rand(BATCH, n) * 2 - 1
            r, e = torch.randn(BATCH, 1), torch.randn(BATCH, 1)
            for _ in range(20):
                update(nets, targets, opts, s, a, r, e, -0.5, 0.5)
            best = float("inf")
            for _ in range(20):
                t0 = time.perf_counter()
                for _ in range(10):
                    update(nets, targets, opts, s, a, r, e, -0.5, 0.5)
                best = min(best, (time.perf_counter() - t0) / 10)
            name = "lc-td3" if surrogate else "td3"
            print(f"| {n} | {name} | {1e3 * best:.2f} |")


if __name__ == "__main__":
    main()
