#!/usr/bin/env python3
"""The HInt MPPI plan of `hint-bench plan`, in PyTorch, with the same weights.

Reads a perception and a dynamics model directory (config.json + weights.safetensors in the
layout documented in models/src/weights.rs), an image (54 x 96 x 3 raw bytes) and a state, and
times whole plans: encode the image, sample K smoothed action sequences, roll them out through the
dynamics MLP and the perception head, score them with the goal-angle reward, and take the MPPI
weighted mean. Prints JSON with median_ms. Called by `hint-bench plan` through $HINT_PYTHON.
"""
import json
import math
import time

import torch
import torch.nn.functional as F
from safetensors.torch import load_file

import plan_cli


def load(d):
    with open(f"{d}/config.json") as f:
        cfg = json.load(f)
    return cfg, load_file(f"{d}/weights.safetensors")


def encoder(w, img):
    x = img
    for i in (1, 2, 3):
        x = F.relu(F.conv2d(x, w[f"encoder.conv{i}.weight"], w[f"encoder.conv{i}.bias"], stride=2))
    fmap = x.flatten(2).transpose(1, 2).flatten(1)  # channel-last cells, for attention
    x = x.flatten(1)
    n = sum(1 for k in w if k.startswith("encoder.dense.") and k.endswith(".weight"))
    for i in range(n):
        x = F.linear(x, w[f"encoder.dense.{i}.weight"], w[f"encoder.dense.{i}.bias"])
        if i % 2 == 0 and i + 1 < n:
            x = F.relu(x)
    if "head.attend.weight" in w:
        x = torch.cat([x, fmap], 1)
    return x


def lstm_cell(w, cfg):
    """torch.nn.LSTMCell holding the head's LSTM weights (PyTorch's own layout)."""
    wih = w["head.lstm.weight_ih"]
    cell = torch.nn.LSTMCell(wih.shape[1], cfg["lstm_hidden"])
    with torch.no_grad():
        cell.weight_ih.copy_(wih)
        cell.weight_hh.copy_(w["head.lstm.weight_hh"])
        cell.bias_ih.copy_(w["head.lstm.bias"])
        cell.bias_hh.zero_()
    return cell


def head(w, cfg, init, dp):
    hid = cfg["lstm_hidden"]
    k, horizon, _ = dp.shape
    h = init[:, :hid].expand(k, hid).contiguous()
    c = init[:, hid:2 * hid].expand(k, hid).contiguous()
    x = dp / torch.tensor(cfg["pose_scale"])
    n = len(cfg["pose_embed"])
    last_in = x
    for i in range(n):
        last_in = x
        x = F.linear(x, w[f"head.pose.{i}.weight"], w[f"head.pose.{i}.bias"])
        if i + 1 < n:
            x = F.relu(x)
    if cfg.get("attention"):
        # Softmax over the map's cells from the last pose layer's input, then their features.
        cells = w["head.attend.weight"].shape[0]
        fmap = init[0, 2 * hid:].reshape(cells, -1)
        a = torch.softmax(F.linear(last_in, w["head.attend.weight"], w["head.attend.bias"]), -1)
        x = torch.cat([x, a @ fmap], -1)
    cell = w["lstm_cell"]
    outs = []
    for t in range(horizon):
        h, c = cell(x[:, t], (h, c))
        outs.append(F.linear(F.relu(F.linear(h, w["head.out1.weight"], w["head.out1.bias"])), w["head.out2.weight"], w["head.out2.bias"]))
    return torch.sigmoid(torch.cat(outs, 1))


def dynamics(w, cfg, state, actions):
    lo, hi = torch.tensor(cfg["action_low"]), torch.tensor(cfg["action_high"])
    a = (actions - (lo + hi) / 2) / ((hi - lo) / 2)
    k = a.shape[0]
    x = a.reshape(k, -1)
    if cfg["state_dim"] > 0:
        s = (state / torch.tensor(cfg["state_scale"])).expand(k, -1)
        x = torch.cat([s, x], 1)
    n = len(cfg["hidden"]) + 1
    for i in range(n):
        x = F.linear(x, w[f"dynamics.layers.{i}.weight"], w[f"dynamics.layers.{i}.bias"])
        if i + 1 < n:
            x = F.relu(x)
    return x.reshape(k, cfg["horizon"], 3) * torch.tensor(cfg["output_scale"])


def bearing(x, y):
    return torch.atan2(-x, y)


def wrap(a):
    return a - 2 * math.pi * torch.round(a / (2 * math.pi))


def reward(dp, prob, actions, goal):
    gx, gy = goal
    x, y, yaw = dp[..., 0], dp[..., 1], dp[..., 2]
    angle = wrap(bearing(gx - x, gy - y) - yaw).abs().sum(1)
    progress = math.hypot(gx, gy) - torch.sqrt((gx - x[:, -1]) ** 2 + (gy - y[:, -1]) ** 2)
    return -prob.sum(1) - 0.3 * angle + progress - 0.05 * actions.abs().sum((1, 2))


def plan(pw, pcfg, dw, dcfg, img, state, mean, k, goal, gen):
    lo, hi = torch.tensor(dcfg["action_low"]), torch.tensor(dcfg["action_high"])
    init = encoder(pw, img)
    sigma = (hi - lo) / 2
    eps = torch.randn(k, dcfg["horizon"], len(lo), generator=gen) * sigma
    u = mean + eps
    beta = 0.6
    acts = []
    prev = mean[0].expand(k, -1)
    for t in range(dcfg["horizon"]):
        a = torch.clamp(beta * u[:, t] + (1 - beta) * prev, lo, hi)
        acts.append(a)
        prev = a
    actions = torch.stack(acts, 1)
    dp = dynamics(dw, dcfg, state, actions)
    prob = head(pw, pcfg, init, dp)
    r = reward(dp, prob, actions, goal)
    wts = torch.exp(50.0 * (r - r.max()))
    return (wts[:, None, None] * actions).sum(0) / wts.sum()


def main():
    args = plan_cli.parse_args(__doc__)
    # Subnormal weights (weight decay leaves many: 22 % of perception version 2's) take x86's slow
    # path in every product; hint's packer flushes them to zero, XLA runs flush-to-zero, so
    # PyTorch does too here. No result changes by anything a float32 holds above 1.2e-38.
    torch.set_flush_denormal(True)
    pcfg, pw = load(args.perception)
    dcfg, dw = load(args.dynamics)
    pw["lstm_cell"] = lstm_cell(pw, pcfg)
    raw = torch.frombuffer(bytearray(open(args.image, "rb").read()), dtype=torch.uint8)
    img = (raw.reshape(1, 54, 96, 3).permute(0, 3, 1, 2).float() * (2 / 255) - 1).contiguous()
    state = torch.tensor([float(v) for v in args.state.split(",") if v], dtype=torch.float32)
    lo, hi = torch.tensor(dcfg["action_low"]), torch.tensor(dcfg["action_high"])
    mean = ((lo + hi) / 2).expand(dcfg["horizon"], -1).clone()
    gen = torch.Generator().manual_seed(args.seed)
    times = []
    with torch.inference_mode():
        for i in range(args.iterations + 3):
            t0 = time.perf_counter()
            new_mean = plan(pw, pcfg, dw, dcfg, img, state, mean, args.samples, (2.0, 8.0), gen)
            dt = (time.perf_counter() - t0) * 1e3
            if i == 0:
                first = new_mean[0].tolist()
            if i >= 3:
                times.append(dt)
    plan_cli.report(times, first, torch=torch.__version__, threads=torch.get_num_threads())


if __name__ == "__main__":
    main()
