"""An amortised start: a small CNN per rig, trained once on renders of random poses, that maps a target frame
to a starting u in milliseconds.

    enc = prepare(reg_dir, space, render, renders=2000, seconds=60)   # writes reg_dir/start_encoder.pt
    enc = load(reg_dir, space)                                          # None: absent, stale or unreadable
    u0 = enc.predict(target)                                            # (C, 6) in [0, 1]; locked axes neutral

Training data (everything here, seeded by `seed`; nothing from bench/):
  * probes: every free axis alone at its far end from neutral (one pose per free axis, at most renders // 3);
    their renders also give each axis its EFFECT (mean |gray change| of the downscaled image against the
    neutral render), the per-axis weight of the loss (normalised to mean 1, clipped to 0.02-10);
  * the rest of `renders`: random poses, each free axis in [0, 1]: 40% "uniform" (every free axis U[0, 1]),
    30% "sparse" (1-3 controls moved, each of their free axes with p 0.5 (at least one) to U[0, 1], the rest
    neutral), 30% "dense" (neutral + N(0, s^2) on every free axis, s ~ U[0.05, 0.3] per pose, clipped).
Augmentations: per render one cv2 variant made once at full resolution (per-channel gain 0.85-1.15 and
offset +-12, brightness +-20, Gaussian blur sigma 0.3-1.5, integer shift +-4 px, noise sigma 1-6, JPEG
quality 40-90), and per training step on the downscaled batch (either image, p 0.5 each): per-channel gain
0.8-1.2 / offset +-0.06, blur sigma 0.2-1.0 px (p 0.5), sub-pixel shift +-1.5 px and scale 0.97-1.03, noise
sigma 0-0.03. The input is the image resized to SIZE x SIZE (cv2 INTER_AREA), RGB, each channel standardised
over the image (so gain and offset vanish). Loss: mean over free axes of weight * (sigmoid output - u)^2.

The file is a plain dict for torch.save (tensors, str, numbers, lists) read back with weights_only=True: a
hostile folder cannot make load() run code. It names the registration it was trained for (sha256 of
registration.json and rig_model.npz), the controls and the free mask; any mismatch with the space -> stale.
The registration bundle (rigfit_proto.bundle: registration.json + scene.blend only) does not include it.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

FORMAT = "rigfit.start_encoder/1"
FILE = "start_encoder.pt"
SIZE = 64  # network input: SIZE x SIZE RGB
WIDTHS = (16, 32, 64, 128)  # conv channels, stride 2 each: (B, 3, 64, 64) -> (B, 128, 4, 4)
HIDDEN = 256
NORM = True  # BatchNorm after each conv
logger = logging.getLogger("rigfit.start_encoder")


# -- the network -----------------------------------------------------------------------------------------
class Net(nn.Module):
    def __init__(self, n_out: int, size: int = SIZE, widths=WIDTHS, hidden: int = HIDDEN, norm: bool = NORM):
        super().__init__()
        self.size, self.widths, self.hidden, self.norm = size, tuple(widths), hidden, norm
        layers, c_in = [], 3
        for c in widths:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1, bias=not norm)]
            layers += [nn.BatchNorm2d(c), nn.ReLU(inplace=True)] if norm else [nn.ReLU(inplace=True)]
            c_in = c
        self.features = nn.Sequential(*layers)  # (B, 3, S, S) -> (B, widths[-1], S / 2^L, S / 2^L)
        side = size // 2 ** len(widths)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(c_in * side * side, hidden), nn.ReLU(inplace=True),
                                  nn.Linear(hidden, n_out))  # (B, D) logits

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, 3, S, S) standardised -> (B, D) in (0, 1)
        return torch.sigmoid(self.head(self.features(x)))


def to_input(img: np.ndarray, size: int = SIZE) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (3, size, size) uint8 (area-resized): what the network sees before standardise."""
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 image, got {img.dtype} {img.shape}")
    return np.ascontiguousarray(cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA).transpose(2, 0, 1))


def standardise(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, S, S) float -> each image channel to mean 0, std 1."""
    m, s = x.mean(dim=(2, 3), keepdim=True), x.std(dim=(2, 3), keepdim=True)
    return (x - m) / (s + 1e-3)


# -- training data -----------------------------------------------------------------------------------------
def sample_poses(space, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """n random u (C, 6) of the mix in the module docstring (uniform 40% / sparse 30% / dense 30%)."""
    free, u0 = space.free, space.neutral()
    rows = np.flatnonzero(free.any(axis=1))
    out = []
    for _ in range(n):
        kind = rng.choice(3, p=[0.4, 0.3, 0.3])
        if kind == 0:  # uniform in the search space
            u = rng.uniform(0, 1, free.shape)
        elif kind == 1:  # sparse: 1-3 controls, some of their axes
            u = u0.copy()
            for c in rng.choice(rows, size=min(len(rows), int(rng.integers(1, 4))), replace=False):
                axes = np.flatnonzero(free[c])
                on = rng.random(len(axes)) < 0.5
                on[rng.integers(len(axes))] = True
                u[c, axes[on]] = rng.uniform(0, 1, int(on.sum()))
        else:  # dense: Gaussian around neutral
            u = np.clip(u0 + rng.normal(0, rng.uniform(0.05, 0.3), free.shape), 0, 1)
        out.append(np.where(free, u, u0))
    return out


def probe_poses(space) -> list[np.ndarray]:
    """Each free axis alone at its far end from neutral (1 if u_neutral <= 0.5, else 0): dim poses, in the
    order of np.flatnonzero(space.free)."""
    out = []
    for c, a in zip(*np.nonzero(space.free)):
        u = space.neutral()
        u[c, a] = 1.0 if u[c, a] <= 0.5 else 0.0
        out.append(u)
    return out


def damage(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The once-per-render cv2 variant (full resolution, ranges in the module docstring)."""
    h, w = img.shape[:2]
    f = img.astype(np.float32) * rng.uniform(0.85, 1.15, 3) + rng.uniform(-12, 12, 3) + rng.uniform(-20, 20)
    f = cv2.GaussianBlur(f, (0, 0), float(rng.uniform(0.3, 1.5)))
    dx, dy = (int(v) for v in rng.integers(-4, 5, 2))
    f = cv2.warpAffine(f, np.float32([[1, 0, dx], [0, 1, dy]]), (w, h), borderMode=cv2.BORDER_REPLICATE)
    f += rng.normal(0.0, float(rng.uniform(1, 6)), f.shape).astype(np.float32)
    u8 = np.clip(np.rint(f), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", u8[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 91))])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1] if ok else u8


def augment(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """(B, 3, S, S) float in [0, 1] -> the same with the per-step augmentations (module docstring)."""
    b, _, s, _ = x.shape
    r = lambda *shape: torch.rand(*shape, generator=g)  # noqa: E731
    x = x * (0.8 + 0.4 * r(b, 3, 1, 1)) + 0.12 * (r(b, 3, 1, 1) - 0.5)
    sigma = torch.where(r(b) < 0.5, 0.2 + 0.8 * r(b), torch.zeros(b))  # (B,) blur sigma, 0: none
    k = torch.arange(-2, 3, dtype=torch.float32)
    ker = torch.exp(-k[None] ** 2 / (2 * sigma[:, None].clamp(min=1e-3) ** 2))
    ker = ker / ker.sum(1, keepdim=True)  # (B, 5); sigma 0 -> a delta
    ker = ker.repeat_interleave(3, 0)  # (B*3, 5)
    y = x.reshape(1, b * 3, s, s)
    y = F.conv2d(F.pad(y, (2, 2, 0, 0), mode="replicate"), ker[:, None, None, :], groups=b * 3)
    y = F.conv2d(F.pad(y, (0, 0, 2, 2), mode="replicate"), ker[:, None, :, None], groups=b * 3)
    x = y.reshape(b, 3, s, s)
    scale = 0.97 + 0.06 * r(b)
    shift = (r(b, 2) - 0.5) * 2 * 1.5 * 2 / s  # +-1.5 px in normalised coordinates
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0], theta[:, 1, 1], theta[:, :, 2] = scale, scale, shift
    x = F.grid_sample(x, F.affine_grid(theta, list(x.shape), align_corners=False), padding_mode="border",
                      align_corners=False)
    x = x + torch.randn(x.shape, generator=g) * (0.03 * r(b, 1, 1, 1))
    return x.clamp(0, 1)


# -- the encoder -------------------------------------------------------------------------------------------
def identity(reg_dir: str | Path) -> dict:
    """What the file was trained for: sha256 of registration.json and of rig_model.npz ("" when absent)."""
    d = Path(reg_dir)
    sha = lambda p: hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else ""  # noqa: E731
    return {"registration_sha256": sha(d / "registration.json"), "rig_model_sha256": sha(d / "rig_model.npz")}


class StartEncoder:
    def __init__(self, net: Net, space, size: int = SIZE, meta: dict | None = None):
        self.net, self.space, self.size, self.meta = net.eval(), space, size, meta or {}
        self._free = np.asarray(space.free, bool)

    def predict_batch(self, targets: list[np.ndarray]) -> list[np.ndarray]:
        """(H, W, 3) uint8 RGB frames -> u (C, 6) each: free axes from the network, the others neutral."""
        x = torch.from_numpy(np.stack([to_input(t, self.size) for t in targets])).float() / 255  # (B, 3, S, S)
        with torch.no_grad():
            y = self.net(standardise(x)).double().numpy()  # (B, D)
        out = []
        for row in y:
            u = self.space.neutral()
            u[self._free] = row
            out.append(u)
        return out

    def predict(self, target: np.ndarray) -> np.ndarray:
        return self.predict_batch([target])[0]


def training_set(space, render: Callable[[list[np.ndarray]], list[np.ndarray]], renders: int, seed: int = 0,
                 chunk: int = 256, say: Callable[[str], None] = logger.info) -> dict:
    """Render the training poses (probes first, at most renders // 3 of them, then sample_poses) and their cv2
    variants: {"u": (N, C, 6), "clean", "damaged": (N, 3, S, S) uint8, "weight": (D,) per free axis,
    "seconds": rendering + variants}."""
    rng = np.random.default_rng([seed, 0x5E, 0xE7C])  # a 3-word seed: no 2-word [seed, i] stream equals it
    probes = probe_poses(space)[:max(renders // 3, 0)]
    us = probes + sample_poses(space, max(1, renders - len(probes)), rng)
    t0 = time.monotonic()
    (neutral_img,) = render([space.neutral()])
    clean, damaged = [], []  # (3, S, S) uint8 each
    for i in range(0, len(us), chunk):
        for img in render(us[i:i + chunk]):
            clean.append(to_input(img))
            damaged.append(to_input(damage(img, rng)))
        say(f"start encoder: rendered {len(clean)}/{len(us)} ({time.monotonic() - t0:.1f} s)")
    # loss weight per free axis: its probe's mean |gray change| at the input size (unprobed axes: the mean)
    gray = lambda a: a.astype(np.float32).mean(0) / 255  # noqa: E731  (3, S, S) -> (S, S)
    base = gray(to_input(neutral_img))
    effect = np.array([np.abs(gray(clean[k]) - base).mean() for k in range(len(probes))])  # (P,)
    fill = effect.mean() if len(effect) else 1.0
    effect = np.concatenate([effect, np.full(int(space.dim) - len(effect), fill)])  # (D,)
    w = np.clip(effect / max(effect.mean(), 1e-9), 0.02, 10.0)
    return {"u": np.stack(us), "clean": np.stack(clean), "damaged": np.stack(damaged), "weight": w / w.mean(),
            "seconds": time.monotonic() - t0}


def train(space, data: dict, *, seconds: float | None = 60.0, epochs: int | None = None, seed: int = 0,
          batch: int = 64, lr: float = 2e-3, widths=WIDTHS, hidden: int = HIDDEN, norm: bool = NORM,
          say: Callable[[str], None] = logger.info) -> tuple[Net, dict]:
    """Train a Net on a training_set until `seconds` or `epochs` run out (the first; one must be given)."""
    if seconds is None and epochs is None:
        raise ValueError("the start encoder needs a training budget: seconds or epochs")
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    free_idx = np.flatnonzero(np.asarray(space.free, bool).ravel())
    X = torch.from_numpy(data["clean"])  # (N, 3, S, S) uint8
    Xd = torch.from_numpy(data["damaged"])  # (N, 3, S, S) uint8
    Y = torch.from_numpy(data["u"].reshape(len(X), -1)[:, free_idx]).float()  # (N, D)
    w = torch.tensor(data["weight"], dtype=torch.float32)  # (D,)
    n = len(X)
    n_val = min(100, n // 20) if n >= 200 else 0
    val, tr = torch.arange(n - n_val, n), torch.arange(n - n_val)  # held out: the last poses (random ones)
    net = Net(len(free_idx), X.shape[-1], widths, hidden, norm)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    total = None if epochs is None else epochs * max(1, math.ceil(len(tr) / batch))
    t0, step, loss_avg = time.monotonic(), 0, float("nan")
    net.train()
    while True:
        frac = max((time.monotonic() - t0) / seconds if seconds else 0.0, step / total if total else 0.0)
        if frac >= 1.0:
            break
        for group in opt.param_groups:  # warm-up, then cosine decay over the budget
            group["lr"] = lr * min(1.0, (step + 1) / 50) * 0.5 * (1 + math.cos(math.pi * frac))
        idx = tr[torch.randint(len(tr), (batch,), generator=g)]
        pick = (torch.rand(batch, generator=g) < 0.5)[:, None, None, None]
        x = torch.where(pick, Xd[idx], X[idx]).float() / 255  # (B, 3, S, S)
        loss = ((net(standardise(augment(x, g))) - Y[idx]) ** 2 * w).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        loss_avg = loss.item() if step == 1 else 0.98 * loss_avg + 0.02 * loss.item()
        if step % 500 == 0:
            say(f"start encoder: step {step} loss {loss_avg:.4f} ({time.monotonic() - t0:.0f} s)")
    net.eval()
    val_loss = None
    if n_val:
        with torch.no_grad():
            val_loss = float(((net(standardise(X[val].float() / 255)) - Y[val]) ** 2 * w).mean())
    return net, {"seconds_train": time.monotonic() - t0, "steps": step, "train_loss": loss_avg, "val_loss": val_loss}


def prepare(reg_dir: str | Path, space, render: Callable[[list[np.ndarray]], list[np.ndarray]], *,
            renders: int = 2000, seconds: float | None = 60.0, epochs: int | None = None, seed: int = 0,
            chunk: int = 512, save: bool = True, log: Callable[[str], None] | None = None) -> StartEncoder:
    """Render `renders` training poses through `render` (lists of <= `chunk` u: it should spread a list over
    the pool's workers; fit.py's closure splits only at MAX_POSES = 256, so 512 keeps 2 workers busy), train
    until `seconds` or `epochs` run out, save reg_dir/start_encoder.pt (unless save=False). Its meta says the
    cost: renders (training poses; +1 neutral render), seconds_render, seconds_train, steps, losses."""
    if seconds is None and epochs is None:
        raise ValueError("the start encoder needs a training budget: seconds or epochs")
    if space.dim == 0 or renders < 1:
        raise ValueError("the start encoder needs free axes and at least one training render")
    say = log or logger.info
    ident = identity(reg_dir)  # before the work: a registration replaced meanwhile makes the file stale
    data = training_set(space, render, renders, seed, chunk, say)
    net, stats = train(space, data, seconds=seconds, epochs=epochs, seed=seed, say=say)
    meta = {"renders": len(data["u"]), "seconds_render": data["seconds"], **stats, "seed": seed}
    say(f"start encoder: {meta['renders']} renders in {meta['seconds_render']:.1f} s, {meta['steps']} steps in "
        f"{meta['seconds_train']:.1f} s, loss {meta['train_loss']:.4f}, held-out {meta['val_loss']}")
    if save:
        write(reg_dir, space, net, meta, ident)
    return StartEncoder(net, space, int(data["clean"].shape[-1]), meta)


def write(reg_dir: str | Path, space, net: Net, meta: dict, ident: dict | None = None) -> Path:
    """Save reg_dir/start_encoder.pt (atomically): the net's weights, its shape, what it was trained for."""
    doc = {"format": FORMAT, "identity": ident or identity(reg_dir), "names": list(space.names),
           "free": np.asarray(space.free, bool).tolist(), "size": int(net.size), "widths": list(net.widths),
           "hidden": int(net.hidden), "norm": bool(net.norm), "state_dict": net.state_dict(), "meta": meta}
    path = Path(reg_dir) / FILE
    tmp = path.with_name(f".{FILE}.{os.getpid()}.part")
    torch.save(doc, tmp)
    os.replace(tmp, path)
    return path


def load(reg_dir: str | Path, space) -> StartEncoder | None:
    """The encoder of reg_dir for `space`, or None: absent, stale (another registration, rig model, controls
    or free mask) or unreadable (a warning). Never unpickles anything but tensors and plain containers."""
    path = Path(reg_dir) / FILE
    if not path.is_file():
        return None
    try:
        doc = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} file")
        if (doc.get("identity") != identity(reg_dir) or doc.get("names") != list(space.names)
                or doc.get("free") != np.asarray(space.free, bool).tolist()):
            logger.info("%s is stale for this registration or control space: ignored", path)
            return None
        size, widths, hidden = int(doc["size"]), tuple(int(c) for c in doc["widths"]), int(doc["hidden"])
        if not (16 <= size <= 256 and 1 <= len(widths) <= 6 and size >> len(widths) >= 1
                and all(1 <= c <= 1024 for c in widths) and 1 <= hidden <= 4096):
            raise ValueError(f"implausible network shape: size {size}, widths {widths}, hidden {hidden}")
        net = Net(int(space.dim), size, widths, hidden, bool(doc["norm"]))
        net.load_state_dict(doc["state_dict"])
        return StartEncoder(net, space, size, dict(doc.get("meta") or {}))
    except Exception as e:  # noqa: BLE001 - a corrupt or hostile file is ignored, never fatal
        logger.warning("%s is unreadable, ignored: %s: %s", path, type(e).__name__, str(e)[:200])
        return None
