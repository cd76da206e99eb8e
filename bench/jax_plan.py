#!/usr/bin/env python3
"""The HInt MPPI plan of `hint-bench plan`, in JAX (one jit-compiled function), same weights.

The same computation as bench/torch_plan.py: encode the image, sample K smoothed action
sequences, roll them out through the dynamics MLP and the perception head (lax.scan over the
horizon), score them with the goal-angle reward, take the MPPI weighted mean. The whole plan is
one `jax.jit` function, compiled before timing (XLA fuses the element-wise work). Prints JSON with
median_ms. Called by `hint-bench plan` through $HINT_PYTHON when that interpreter has jax.
"""
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import load_file

import plan_cli


def load(d):
    with open(f"{d}/config.json") as f:
        cfg = json.load(f)
    return cfg, {k: jnp.asarray(v) for k, v in load_file(f"{d}/weights.safetensors").items()}


def linear(x, w, b):
    return x @ w.T + b


def encoder(w, img):
    x = img
    for i in (1, 2, 3):
        x = jax.lax.conv_general_dilated(
            x, w[f"encoder.conv{i}.weight"], (2, 2), "VALID",
            dimension_numbers=("NCHW", "OIHW", "NCHW"))
        x = jax.nn.relu(x + w[f"encoder.conv{i}.bias"][None, :, None, None])
    # channel-last cells of the last convolution, for attention
    fmap = jnp.swapaxes(x.reshape(x.shape[0], x.shape[1], -1), 1, 2).reshape(x.shape[0], -1)
    x = x.reshape(x.shape[0], -1)
    n = sum(1 for k in w if k.startswith("encoder.dense.") and k.endswith(".weight"))
    for i in range(n):
        x = linear(x, w[f"encoder.dense.{i}.weight"], w[f"encoder.dense.{i}.bias"])
        if i % 2 == 0 and i + 1 < n:
            x = jax.nn.relu(x)
    if "head.attend.weight" in w:
        x = jnp.concatenate([x, fmap], 1)
    return x


def head(w, cfg, init, dp):
    hid = cfg["lstm_hidden"]
    k = dp.shape[0]
    h = jnp.broadcast_to(init[:, :hid], (k, hid))
    c = jnp.broadcast_to(init[:, hid:2 * hid], (k, hid))
    x = dp / jnp.asarray(cfg["pose_scale"])
    n = len(cfg["pose_embed"])
    last_in = x
    for i in range(n):
        last_in = x
        x = linear(x, w[f"head.pose.{i}.weight"], w[f"head.pose.{i}.bias"])
        if i + 1 < n:
            x = jax.nn.relu(x)
    if cfg.get("attention"):
        # Softmax over the map's cells from the last pose layer's input, then their features.
        cells = w["head.attend.weight"].shape[0]
        fmap = init[0, 2 * hid:].reshape(cells, -1)
        a = jax.nn.softmax(linear(last_in, w["head.attend.weight"], w["head.attend.bias"]), -1)
        x = jnp.concatenate([x, a @ fmap], -1)
    wih, whh, b = w["head.lstm.weight_ih"], w["head.lstm.weight_hh"], w["head.lstm.bias"]

    def step(carry, xt):
        h, c = carry
        g = xt @ wih.T + h @ whh.T + b
        i, f, gg, o = jnp.split(g, 4, axis=1)
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(gg)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        out = linear(jax.nn.relu(linear(h, w["head.out1.weight"], w["head.out1.bias"])),
                     w["head.out2.weight"], w["head.out2.bias"])
        return (h, c), out[:, 0]

    _, logits = jax.lax.scan(step, (h, c), jnp.swapaxes(x, 0, 1))
    return jax.nn.sigmoid(logits.T)


def dynamics(w, cfg, state, actions):
    lo, hi = jnp.asarray(cfg["action_low"]), jnp.asarray(cfg["action_high"])
    a = (actions - (lo + hi) / 2) / ((hi - lo) / 2)
    k = a.shape[0]
    x = a.reshape(k, -1)
    if cfg["state_dim"] > 0:
        s = jnp.broadcast_to(state / jnp.asarray(cfg["state_scale"]), (k, cfg["state_dim"]))
        x = jnp.concatenate([s, x], 1)
    n = len(cfg["hidden"]) + 1
    for i in range(n):
        x = linear(x, w[f"dynamics.layers.{i}.weight"], w[f"dynamics.layers.{i}.bias"])
        if i + 1 < n:
            x = jax.nn.relu(x)
    return x.reshape(k, cfg["horizon"], 3) * jnp.asarray(cfg["output_scale"])


def wrap(a):
    return a - 2 * math.pi * jnp.round(a / (2 * math.pi))


def reward(dp, prob, actions, goal):
    gx, gy = goal
    x, y, yaw = dp[..., 0], dp[..., 1], dp[..., 2]
    angle = jnp.abs(wrap(jnp.arctan2(-(gx - x), gy - y) - yaw)).sum(1)
    progress = math.hypot(gx, gy) - jnp.sqrt((gx - x[:, -1]) ** 2 + (gy - y[:, -1]) ** 2)
    return -prob.sum(1) - 0.3 * angle + progress - 0.05 * jnp.abs(actions).sum((1, 2))


def make_plan(pw, pcfg, dw, dcfg, k, goal):
    lo, hi = jnp.asarray(dcfg["action_low"]), jnp.asarray(dcfg["action_high"])
    horizon = dcfg["horizon"]

    @jax.jit
    def plan(img, state, mean, key):
        init = encoder(pw, img)
        sigma = (hi - lo) / 2
        u = mean + jax.random.normal(key, (k, horizon, lo.shape[0])) * sigma
        beta = 0.6

        def smooth(prev, ut):
            a = jnp.clip(beta * ut + (1 - beta) * prev, lo, hi)
            return a, a

        _, acts = jax.lax.scan(smooth, jnp.broadcast_to(mean[0], (k, lo.shape[0])),
                               jnp.swapaxes(u, 0, 1))
        actions = jnp.swapaxes(acts, 0, 1)
        dp = dynamics(dw, dcfg, state, actions)
        prob = head(pw, pcfg, init, dp)
        r = reward(dp, prob, actions, goal)
        wts = jnp.exp(50.0 * (r - r.max()))
        return (wts[:, None, None] * actions).sum(0) / wts.sum()

    return plan


def main():
    args = plan_cli.parse_args(__doc__)
    pcfg, pw = load(args.perception)
    dcfg, dw = load(args.dynamics)
    raw = np.frombuffer(open(args.image, "rb").read(), dtype=np.uint8)
    img = jnp.asarray(raw.reshape(1, 54, 96, 3).transpose(0, 3, 1, 2).astype(np.float32) * (2 / 255) - 1)
    state = jnp.asarray([float(v) for v in args.state.split(",") if v], dtype=jnp.float32)
    lo, hi = np.asarray(dcfg["action_low"]), np.asarray(dcfg["action_high"])
    mean = jnp.asarray(np.broadcast_to((lo + hi) / 2, (dcfg["horizon"], len(lo))).astype(np.float32))
    plan = make_plan(pw, pcfg, dw, dcfg, args.samples, (2.0, 8.0))
    key = jax.random.PRNGKey(args.seed)
    times = []
    for i in range(args.iterations + 3):
        key, sub = jax.random.split(key)
        t0 = time.perf_counter()
        new_mean = plan(img, state, mean, sub).block_until_ready()
        dt = (time.perf_counter() - t0) * 1e3
        if i == 0:
            first = np.asarray(new_mean[0]).tolist()
        if i >= 3:  # the first call compiles
            times.append(dt)
    plan_cli.report(times, first, jax=jax.__version__, devices=[str(d) for d in jax.devices()])


if __name__ == "__main__":
    main()
