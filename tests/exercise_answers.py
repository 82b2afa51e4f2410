"""Answers to the course's exercises, right and wrong, for ``tests/test_exercises.py``.

For every check in ``smlib.exercises`` this module registers the teachers' answer (it must
pass), at least three plausible wrong answers a student might write (each must fail) and an
answer that only calls the library (it must fail too: the library is switched off while a
check runs). Each answer is the tuple of arguments the check takes. One section per notebook.
"""

from __future__ import annotations

from typing import Any, Callable

import torch

from smlib import exercises

#: check name -> {"check": the check, "right": [answers], "wrong": {label: answer}, "library": answer}
EXERCISES: dict[str, dict[str, Any]] = {}


def register(check: Callable[..., None], right: list[tuple], wrong: dict[str, tuple], library: tuple) -> None:
    assert len(wrong) >= 3, f"{check.__name__}: register at least three wrong answers"
    EXERCISES[check.__name__] = {"check": check, "right": right, "wrong": wrong, "library": library}


# ----------------------------------------------------------------------------------------------
# notebooks/01
# ----------------------------------------------------------------------------------------------


def _schedule(kind: str, T: int, s: float = 0.008, scale_ends: bool = True, clip: bool = True,
              shift: int = 0, snr_upside_down: bool = False, cumsum: bool = False) -> dict:
    if kind == "linear":
        scale = 1000.0 / T if scale_ends else 1.0
        betas = torch.linspace(scale * 1e-4, scale * 0.02, T, dtype=torch.float64)
    elif kind == "cosine":
        u = (torch.arange(T + 1, dtype=torch.float64) + shift) / T
        f = torch.cos((u + s) / (1 + s) * torch.pi / 2) ** 2
        betas = 1 - f[1:] / f[:-1]
        betas = betas.clamp(max=0.999) if clip else betas
    else:
        raise ValueError(kind)
    alphas = 1 - betas
    alpha_bar = 1 - torch.cumsum(betas, 0) if cumsum else torch.cumprod(alphas, 0)
    snr = (1 - alpha_bar) / alpha_bar if snr_upside_down else alpha_bar / (1 - alpha_bar)
    return {"betas": betas, "alphas": alphas, "alphas_cumprod": alpha_bar, "snr": snr}


def _library_schedule(kind: str, T: int) -> dict:
    from smlib.diffusion import Diffusion

    d = Diffusion(kind, T)
    return {"betas": d.betas, "alphas": d.alphas, "alphas_cumprod": d.alphas_cumprod, "snr": d.snr()}


register(exercises.check_schedules,
         right=[(_schedule,)],
         wrong={"linear ends not scaled for T != 1000": (lambda k, T: _schedule(k, T, scale_ends=False),),
                "cosine not clipped at 0.999": (lambda k, T: _schedule(k, T, clip=False),),
                "cosine grid shifted by one step": (lambda k, T: _schedule(k, T, shift=1),),
                "alpha_bar as 1 - sum of betas": (lambda k, T: _schedule(k, T, cumsum=True),),
                "SNR upside down": (lambda k, T: _schedule(k, T, snr_upside_down=True),),
                "no error for an unknown kind": (lambda k, T: _schedule(k if k in ("linear", "cosine") else "linear", T),)},
         library=(_library_schedule,))


def _q_sample(x0, t, noise, betas, *, sqrt=True, off_by_one=False, shared_t=False, no_broadcast=False):
    alpha_bar = torch.cumprod(1 - betas, 0)
    index = t + 1 if off_by_one else t
    picked = alpha_bar[index.clamp(max=len(betas) - 1)].to(x0.dtype)
    if shared_t:
        picked = picked[:1].expand_as(picked)
    picked = picked[:, None, None] if not no_broadcast else picked
    a, b = (picked.sqrt(), (1 - picked).sqrt()) if sqrt else (picked, 1 - picked)
    return a * x0 + b * noise


register(exercises.check_q_sample,
         right=[(_q_sample,)],
         wrong={"alpha_bar without square roots": (lambda *a: _q_sample(*a, sqrt=False),),
                "alpha_bar of the next step": (lambda *a: _q_sample(*a, off_by_one=True),),
                "one timestep for the whole batch": (lambda *a: _q_sample(*a, shared_t=True),),
                "signal and noise swapped": (lambda x0, t, n, b: _q_sample(n, t, x0, b),)},
         library=(lambda x0, t, noise, betas: __import__("smlib.diffusion", fromlist=["Diffusion"]).Diffusion()
                  .q_sample(x0, t, noise),))


def _crossing(betas, *, below: bool = True, snr_of_alpha: bool = False, last: bool = False):
    alpha_bar = torch.cumprod(1 - betas, 0)
    snr = alpha_bar if snr_of_alpha else alpha_bar / (1 - alpha_bar)
    hits = torch.nonzero(snr < 1 if below else snr > 1)
    return int(hits[-1] if last else hits[0])


register(exercises.check_snr_crossing,
         right=[(_crossing,)],
         wrong={"alpha_bar < 1 instead of SNR < 1": (lambda b: _crossing(b, snr_of_alpha=True),),
                "the last step above 1": (lambda b: _crossing(b, below=False, last=True),),
                "the first step above 1": (lambda b: _crossing(b, below=False),),
                "the last step below 1": (lambda b: _crossing(b, last=True),)},
         library=(lambda betas: int(torch.nonzero(__import__("smlib.diffusion", fromlist=["Diffusion"])
                                                  .Diffusion().snr() < 1)[0]),))


# ----------------------------------------------------------------------------------------------
# notebooks/00
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/02
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/03
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/04
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/05
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/06
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# notebooks/07
# ----------------------------------------------------------------------------------------------


import dataclasses

import numpy as np
import scipy.linalg


def _fid(a, b, *, ddof=1, root="sqrtm", two=2.0, squared_mean=True):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    s_a, s_b = np.atleast_2d(np.cov(a, rowvar=False, ddof=ddof)), np.atleast_2d(np.cov(b, rowvar=False, ddof=ddof))
    diff = a.mean(0) - b.mean(0)
    mean_term = diff @ diff if squared_mean else np.sqrt(diff @ diff)
    if root == "sqrtm":
        trace = np.trace(scipy.linalg.sqrtm(s_a @ s_b)).real
    elif root == "none":  # the product without its square root
        trace = np.trace(s_a @ s_b)
    elif root == "elementwise":
        trace = np.trace(np.sqrt(np.abs(s_a @ s_b)))
    else:  # the square root of the trace
        trace = np.sqrt(np.trace(s_a @ s_b))
    return float(mean_term + np.trace(s_a) + np.trace(s_b) - two * trace)


def _fid_by_eigh(a, b):  # another right answer: the symmetric route
    s_a, s_b = np.cov(a, rowvar=False, ddof=1).reshape(a.shape[1], -1), np.cov(b, rowvar=False, ddof=1).reshape(b.shape[1], -1)
    w, v = np.linalg.eigh(s_a)
    root = v @ np.diag(np.sqrt(np.clip(w, 0, None))) @ v.T
    trace = np.sqrt(np.clip(np.linalg.eigvalsh(root @ s_b @ root), 0, None)).sum()
    return float(((a.mean(0) - b.mean(0)) ** 2).sum() + np.trace(s_a) + np.trace(s_b) - 2 * trace)


register(exercises.check_fid,
         right=[(_fid,), (_fid_by_eigh,)],
         wrong={"population covariances (ddof=0)": (lambda a, b: _fid(a, b, ddof=0),),
                "no matrix square root": (lambda a, b: _fid(a, b, root="none"),),
                "element-wise square root of the product": (lambda a, b: _fid(a, b, root="elementwise"),),
                "square root of the trace": (lambda a, b: _fid(a, b, root="trace"),),
                "cross term without the factor 2": (lambda a, b: _fid(a, b, two=1.0),),
                "distance of the means not squared": (lambda a, b: _fid(a, b, squared_mean=False),)},
         library=(lambda a, b: __import__("smlib.metrics", fromlist=["fid"]).fid(a, b),))


def _clip_bootstrap(metric, a, b, groups_a, groups_b, n_boot=200, seed=0, *, level=0.95, rows=False, paired=True,
                    replace=True, sides="two", normal=False, recentre=True, only_a=False, draws=None):
    rng = np.random.default_rng(seed)
    point = metric(a, b)
    clips = np.union1d(groups_a, groups_b)
    replicates = []
    for _ in range(n_boot):
        if rows:
            rows_a, rows_b = rng.integers(0, len(a), len(a)), rng.integers(0, len(b), len(b))
        else:
            count = len(clips) if draws is None else draws(a, b, clips)
            drawn = clips[rng.integers(0, len(clips), count)] if replace else rng.permutation(clips)
            other = drawn if paired else clips[rng.integers(0, len(clips), count)]
            rows_a = np.concatenate([np.flatnonzero(groups_a == c) for c in drawn])
            rows_b = np.arange(len(b)) if only_a else np.concatenate([np.flatnonzero(groups_b == c) for c in other])
        replicates.append(metric(a[rows_a], b[rows_b]))
    replicates = np.array(replicates)
    if recentre:
        replicates = replicates - (replicates.mean() - point)
    if normal:
        spread = 1.959964 * replicates.std(ddof=1)
        return point - spread, point + spread
    tail = 100 * (1 - level) / 2
    if sides == "upper":
        return float(np.percentile(replicates, 0)), float(np.percentile(replicates, 100 - 2 * tail))
    return tuple(float(v) for v in np.percentile(replicates, [tail, 100 - tail]))


register(exercises.check_clip_bootstrap,
         right=[(_clip_bootstrap,)],
         wrong={"resampling windows instead of clips": (lambda *args: _clip_bootstrap(*args, rows=True),),
                "a 90% interval": (lambda *args: _clip_bootstrap(*args, level=0.90),),
                "one-sided (the lowest replicate to the 95th percentile)": (lambda *args: _clip_bootstrap(*args, sides="upper"),),
                "normal approximation (point +- 1.96 sd)": (lambda *args: _clip_bootstrap(*args, normal=True),),
                "the two sets drawn independently": (lambda *args: _clip_bootstrap(*args, paired=False),),
                "only the first set resampled": (lambda *args: _clip_bootstrap(*args, only_a=True),),
                "clips drawn without replacement": (lambda *args: _clip_bootstrap(*args, replace=False),),
                "as many clips drawn as there are rows": (lambda *args: _clip_bootstrap(*args, draws=lambda a, b, c: len(a)),),
                "replicates not re-centred": (lambda *args: _clip_bootstrap(*args, recentre=False),)},
         library=(lambda metric, a, b, ga, gb, n_boot, seed: __import__("smlib.metrics", fromlist=["bootstrap_ci"])
                  .bootstrap_ci(metric, a, b, n_boot=n_boot, seed=seed, groups_a=ga, groups_b=gb),))


def _matched_floor(train, train_styles, train_contents, reference, ref_styles, ref_contents, metric, repeats=5,
                   seed=0, *, match="pair", replace="when_short", fallback="content", ddof=0, same_seed=False):
    rng = np.random.default_rng(seed)
    values = []
    for _ in range(repeats):
        if same_seed:
            rng = np.random.default_rng(seed)
        picks = np.empty(len(reference), np.int64)
        for s, c in set(zip(ref_styles.tolist(), ref_contents.tolist())):
            want = np.flatnonzero((ref_styles == s) & (ref_contents == c))
            if match == "pair":
                pool = np.flatnonzero((train_styles == s) & (train_contents == c))
            elif match == "style":
                pool = np.flatnonzero(train_styles == s)
            else:
                pool = np.arange(len(train))
            if len(pool) == 0:
                pool = np.flatnonzero(train_contents == c if fallback == "content" else train_styles == s)
            with_replacement = True if replace == "always" else len(pool) < len(want)
            picks[want] = rng.choice(pool, len(want), replace=with_replacement)
        values.append(metric(train[picks], reference))
    return float(np.mean(values)), float(np.std(values, ddof=ddof))


register(exercises.check_matched_floor,
         right=[(_matched_floor,)],
         wrong={"random training rows (labels not matched)": (lambda *a: _matched_floor(*a, match="none"),),
                "matching the style only": (lambda *a: _matched_floor(*a, match="style"),),
                "always with replacement": (lambda *a: _matched_floor(*a, replace="always"),),
                "unseen pairs fall back to the same style": (lambda *a: _matched_floor(*a, fallback="style"),),
                "std with ddof=1": (lambda *a: _matched_floor(*a, ddof=1),),
                "the same draw in every repeat": (lambda *a: _matched_floor(*a, same_seed=True),)},
         library=(lambda train, ts, tc, ref, rs, rc, metric, repeats, seed:
                  __import__("smlib.metrics", fromlist=["matched_real_floor"])
                  .matched_real_floor(train, ref, (ts, tc), (rs, rc), seed=seed, repeats=repeats, metric=metric),))


# ----------------------------------------------------------------------------------------------
# notebooks/08
# ----------------------------------------------------------------------------------------------


def _new_variant(data, classifiers, out_dir, budget, steps, *, variant="full", change=None, honour_steps=True,
                 windows="unpadded", own_classifiers=False, dump=True):
    from smlib import ablation
    from smlib.evaluate import evaluate_model
    from smlib.runs import load_run
    from smlib.train import train

    cfg = ablation.variant_config(variant, budget, seed=0, max_steps=steps if honour_steps else None)
    change = {"foot_skate": 0.0} if change is None else change
    cfg = dataclasses.replace(cfg, losses=dataclasses.replace(cfg.losses, **change))
    train(cfg, data, out_dir, progress=False)
    return evaluate_model(load_run(out_dir), data, None if own_classifiers else classifiers,
                          n_samples=budget.n_samples, sampling_steps=budget.sampling_steps, seed=0,
                          n_boot=budget.n_boot, windows=windows, say=lambda message: None,
                          features_path=out_dir / "features.npz" if dump else None)


register(exercises.check_new_variant,
         right=[(_new_variant,)],
         wrong={"the existing no_physical variant (velocity and acceleration off too)":
                    (lambda *a: _new_variant(*a, variant="no_physical", change={}),),
                "the foot-contact term switched off instead": (lambda *a: _new_variant(*a, change={"use_foot": False}),),
                "the budget's steps instead of the requested ones": (lambda *a: _new_variant(*a, honour_steps=False),),
                "scored against every held-out window, padded ones included": (lambda *a: _new_variant(*a, windows="all"),),
                "scored with classifiers of its own": (lambda *a: _new_variant(*a, own_classifiers=True),),
                "no features dumped": (lambda *a: _new_variant(*a, dump=False),)},
         library=(lambda data, classifiers, out_dir, budget, steps: __import__("smlib.ablation", fromlist=["x"])
                  .run_ablation(budget, data, out_dir, variants=("no_physical",), max_steps=steps, progress=False),))


def _ratio_interval(generated, reference, real, groups, real_groups, metric, n_boot=200, seed=0, *, level=0.95,
                    paired=True, real_too=True, rows=False, normal=False, centre="median"):
    rng = np.random.default_rng(seed)
    point = metric(generated, real) / metric(reference, real)
    clips = np.union1d(groups, real_groups)
    take = lambda g, drawn: np.concatenate([np.flatnonzero(g == c) for c in drawn])
    logs = []
    for _ in range(n_boot):
        drawn = clips[rng.integers(0, len(clips), len(clips))]
        if rows:
            pairs, other, r = (rng.integers(0, len(generated), len(generated)),) * 2 + (rng.integers(0, len(real), len(real)),)
        else:
            pairs = take(groups, drawn)
            other = pairs if paired else take(groups, clips[rng.integers(0, len(clips), len(clips))])
            r = take(real_groups, drawn) if real_too else np.arange(len(real))
        logs.append(np.log(metric(generated[pairs], real[r])) - np.log(metric(reference[other], real[r])))
    logs = np.array(logs)
    if normal:
        spread = 1.959964 * logs.std(ddof=1)
        return point, point * np.exp(-spread), point * np.exp(spread)
    logs -= (np.median(logs) if centre == "median" else logs.mean()) - np.log(point)
    tail = 100 * (1 - level) / 2
    low, high = np.exp(np.percentile(logs, [tail, 100 - tail]))
    return float(point), float(low), float(high)


register(exercises.check_ratio_interval,
         right=[(_ratio_interval,)],
         wrong={"a 90% interval": (lambda *a: _ratio_interval(*a, level=0.90),),
                "one-sided resample (the real set kept whole)": (lambda *a: _ratio_interval(*a, real_too=False),),
                "unpaired (the two models' rows drawn independently)": (lambda *a: _ratio_interval(*a, paired=False),),
                "normal approximation of the log-ratio": (lambda *a: _ratio_interval(*a, normal=True),),
                "resampling windows instead of clips": (lambda *a: _ratio_interval(*a, rows=True),),
                "re-centred on the mean instead of the median": (lambda *a: _ratio_interval(*a, centre="mean"),)},
         library=(lambda gen, ref, real, groups, real_groups, metric, n_boot, seed:
                  __import__("smlib.ablation", fromlist=["ratio_interval"]).ratio_interval(
                      gen, ref, real, n_boot=n_boot, seed=seed, groups=groups, real_groups=real_groups),))


# ----------------------------------------------------------------------------------------------
# notebooks/09
# ----------------------------------------------------------------------------------------------


def _clip_predictions(classifiers, clips, *, how="mean", mode="eval", windows="all"):
    from smlib.classifiers import classifier_input
    from smlib.windows import make_windows

    cut = [make_windows(c)[:1] if windows == "first" else make_windows(c) for c in clips]
    bounds = np.cumsum([0] + [len(w) for w in cut])
    x = classifier_input(classifiers.normalizer, np.concatenate(cut))
    labels = []
    for net in (classifiers.content, classifiers.style):
        with torch.no_grad():
            logits = (net.eval() if mode == "eval" else net.train())(x)
        scores = torch.softmax(logits, -1).numpy() if how != "logits" else logits.numpy()
        if how == "vote":
            labels.append(np.array([np.bincount(scores[a:b].argmax(-1), minlength=scores.shape[1]).argmax()
                                    for a, b in zip(bounds[:-1], bounds[1:])]))
        else:
            labels.append(np.array([scores[a:b].mean(0).argmax() for a, b in zip(bounds[:-1], bounds[1:])]))
    return tuple(labels)


register(exercises.check_clip_predictions,
         right=[(_clip_predictions,)],
         wrong={"a majority vote of the windows": (lambda c, clips: _clip_predictions(c, clips, how="vote"),),
                "mean logits instead of mean probabilities": (lambda c, clips: _clip_predictions(c, clips, how="logits"),),
                "dropout left on (training mode)": (lambda c, clips: _clip_predictions(c, clips, mode="train"),),
                "the first window only": (lambda c, clips: _clip_predictions(c, clips, windows="first"),),
                "content and style swapped": (lambda c, clips: _clip_predictions(c, clips)[::-1],)},
         library=(lambda classifiers, clips: __import__("smlib.evaluate", fromlist=["x"]).clip_predictions(classifiers, clips),))


def _leave_style_out(data, style, *, refit=True, move=True, validation=True, copy=True, rename=True):
    from smlib.normalize import Normalizer
    from smlib.windows import window_clips
    from smlib.xia import STYLES

    if style not in STYLES:
        raise ValueError(f"unknown style {style!r}")
    label = STYLES.index(style)
    split = np.where(data.clip_styles == label, "heldout" if move else "dropped", data.clip_split)
    train = data.train.subset(data.train.styles != label)
    kept_validation = data.validation.subset(data.validation.styles != label) if validation else data.validation
    heldout = window_clips(data.clips, data.clip_styles, data.clip_contents, np.flatnonzero(split == "heldout"),
                           data.quaternion_signs)
    normalizer = Normalizer.fit(train.windows, data.normalizer.std_floor) if refit else data.normalizer
    changes = dict(clip_split=split, train=train, validation=kept_validation, heldout=heldout, normalizer=normalizer,
                   split_rule=f"{data.split_rule}-without-{style}" if rename else data.split_rule)
    if copy:
        return dataclasses.replace(data, **changes)
    for key, value in changes.items():
        setattr(data, key, value)
    return data


register(exercises.check_leave_style_out,
         right=[(_leave_style_out,)],
         wrong={"the normaliser kept (fitted with the left-out style)": (lambda d, s: _leave_style_out(d, s, refit=False),),
                "the style's clips dropped, not held out": (lambda d, s: _leave_style_out(d, s, move=False),),
                "validation windows of the style kept": (lambda d, s: _leave_style_out(d, s, validation=False),),
                "the data changed in place": (lambda d, s: _leave_style_out(d, s, copy=False),),
                "split_rule not renamed": (lambda d, s: _leave_style_out(d, s, rename=False),)},
         library=(lambda data, style: __import__("smlib.data", fromlist=["PreparedData"]).PreparedData.from_clips(
             [n for n, st in zip(data.clip_names, data.clip_styles) if st != __import__("smlib.xia", fromlist=["x"]).STYLES.index(style)],
             [c for c, st in zip(data.clips, data.clip_styles) if st != __import__("smlib.xia", fromlist=["x"]).STYLES.index(style)]),))
