"""The training loop behaviour cloning and consistency distillation share.

    run = SupervisedRun(cfg.out, model, ema, opt, gen)             # resumes out/resume.* if there
    summary = fit(cfg, run, step_loss, lr_at, save, terms=["loss"], desc="bc lift")

Each iteration sets the learning rate, takes ``step_loss()`` (a dict of scalar tensors; its
``"loss"`` is the one minimised, the others are logged beside it), steps AdamW, and moves the EMA
of the weights (from iteration ``ema_start`` on, copied there first). Every ``log_every``
iterations log.csv gets the window's mean of each term; every ``checkpoint_every`` iterations, and
at the end, ``save(step, elapsed, final)`` writes the checkpoint and the resume state.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from .configs import SupervisedConfig
from .resume import SupervisedRun


def fit(
    cfg: SupervisedConfig,
    run: SupervisedRun,
    step_loss: Callable[[], dict[str, torch.Tensor]],
    lr_at: Callable[[int], float],
    save: Callable[[int, float, bool], None],
    terms: list[str],
    desc: str,
    ema_start: int = 0,
) -> dict[str, Any]:
    """Train from ``run``'s step to ``cfg.iterations``; returns the last logged means and the wall time."""
    model, ema, opt = run.model, run.ema, run.optimizer
    step, elapsed = run.step, run.elapsed
    log_f, log = run.open_log(["iteration", *terms, "lr", "elapsed_s"])
    window: list[list[float]] = []
    last: dict[str, float] = {}
    bar = tqdm(total=cfg.iterations, initial=step, desc=desc, unit="it", mininterval=2.0)
    t_last = time.time()
    try:
        while step < cfg.iterations:
            for g in opt.param_groups:
                g["lr"] = lr_at(step)
            losses = step_loss()
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            opt.step()
            step += 1
            with torch.no_grad():
                if step == ema_start:
                    ema.load_state_dict(model.state_dict())
                elif step > ema_start:
                    for pe, pm in zip(ema.parameters(), model.parameters()):
                        pe.lerp_(pm, 1 - cfg.ema_decay)
            window.append([losses[t].item() for t in terms])
            now = time.time()
            elapsed += now - t_last
            t_last = now
            bar.update(1)
            if step % cfg.log_every == 0:
                last = dict(zip(terms, (float(v) for v in np.mean(window, axis=0))))
                window.clear()
                log.writerow([step, *(f"{last[t]:.6f}" for t in terms), f"{lr_at(step):.2e}", f"{elapsed:.1f}"])
                log_f.flush()
                bar.set_postfix({t: f"{v:.4g}" for t, v in last.items()})
            if step % cfg.checkpoint_every == 0 and step < cfg.iterations:
                save(step, elapsed, False)
        save(step, elapsed, True)
    finally:
        bar.close()
        log_f.close()
    return {"iterations": step, **last, "wall_time_s": round(elapsed, 1), "out": str(cfg.out)}
