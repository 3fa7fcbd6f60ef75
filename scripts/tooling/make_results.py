"""Build docs/results.md from the committed JSON (nothing in the document is typed by hand), and
the table of RL runs in docs/training.md (between its ``runs:begin`` / ``runs:end`` markers).

.venv/bin/python scripts/tooling/make_results.py
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TASKS = ("lift", "can", "square")
PHASES = ("approach", "grasp", "lift", "place")  # d3p_training.trace.PHASES (kept import-free)
HORIZONS = {"lift": 300, "can": 300, "square": 400}  # d3p_sim.TASKS[task].horizon (kept import-free)


def _log_rows(path: Path) -> list[dict[str, str]]:
    """A training log (log.csv) as one dict per row, keyed by its header; [] when there is none."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def in_progress(root: Path) -> set[str]:
    """The runs ``root/in-progress.txt`` names (d3p_policy.golden.in_progress, kept import-free)."""
    path = root / "in-progress.txt"
    lines = path.read_text().splitlines() if path.exists() else []
    return {n for n in (line.split("#", 1)[0].strip() for line in lines) if n}


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def _fmt_min(seconds: float | None) -> str:
    return "—" if seconds is None else f"{seconds / 60:.1f} min"


def _eval_wall(s: dict) -> str:
    """An evaluation summary's wall time; for a run resumed after an interruption, only the part timed."""
    workers = f"{s['workers']} worker processes"
    if s.get("wall_time_s_total") is not None:
        return f"Evaluation wall time: {_fmt_min(s['wall_time_s_total'])} ({workers})."
    return (
        f"Evaluation wall time: not known in total (an interrupted run's part was not timed); the last run "
        f"took {_fmt_min(s.get('wall_time_s_this_run'))} for {s.get('episodes_this_run', '?')} episodes ({workers})."
    )


RL_ROWS = (("D3P", "d3p", "d3p"), ("D3P, seed 1", "d3p-seed1", "d3p"), ("D3P, longer run", "d3p-long", "d3p"), ("DPPO", "dppo", "fixed:10"), ("DPPO", "dppo", "fixed:5"), ("DPPO", "dppo", "fixed:4"),
           ("DPPO", "dppo", "fixed:3"), ("BC", "bc", "fixed:10"), ("BC", "bc", "fixed:5"), ("BC", "bc", "fixed:4"), ("BC", "bc", "fixed:3"),
           ("D3P base", "d3p-base", "fixed:10"), ("D3P base", "d3p-base", "fixed:5"), ("D3P base", "d3p-base", "fixed:4"),
           ("D3P longer run, base", "d3p-long-base", "fixed:10"), ("D3P longer run, base", "d3p-long-base", "fixed:7"))  # fmt: skip


def _rl_section() -> list[str]:
    """The paper's comparison per task: D3P against DPPO and BC at fixed K, same episodes."""
    out: list[str] = []
    tasks = [t for t in TASKS if (ROOT / "results" / "rl" / t).exists()]
    if not tasks:
        return out
    out += ["## D3P against fixed-step DPPO and BC", ""]
    out += [
        "Every cell runs the same episodes (seeds from 100000, full horizon). NFE is per action chunk;",
        "r_acc = Σ NFE of DPPO at K = 10 / Σ NFE of the row's policy over the same episodes (paper eq. 15).",
        '"D3P base" is the D3P checkpoint\'s own base policy at fixed K (its adaptor off), where evaluated;',
        '"D3P, longer run" continues the same run from its last checkpoint for more stage-2 iterations.',
        "",
    ]
    for t in tasks:
        base = ROOT / "results" / "rl" / t
        sums = {k: _load(base / k / "summary.json") for k in dict.fromkeys(key for _, key, _ in RL_ROWS)}
        ref = (sums.get("dppo") or {}).get("samplers", {}).get("fixed:10")
        out += [f"### {t}", "", "| policy | sampler | episodes | NFE | success | return | r_acc |", "|---|---|---|---|---|---|---|"]
        points: dict[str, list[tuple[float, float, float]]] = {}
        for label, key, sampler in RL_ROWS:
            s = (sums.get(key) or {}).get("samplers", {}).get(sampler)
            if not s:
                continue
            racc = f"{ref['nfe_total'] / s['nfe_total']:.2f}" if ref and s["nfe_total"] and s["episodes"] == ref["episodes"] else "—"
            out.append(
                f"| {label} | {sampler} | {s['episodes']} | {s['nfe_mean']:.2f} ± {s['nfe_std']:.2f} | {s['success_rate']:.0%} | "
                f"{s['return_mean']:.1f} ± {s['return_std']:.1f} | {racc} |"
            )
            points.setdefault(label, []).append((s["nfe_mean"], s["success_rate"], s["return_mean"]))
        out.append("")
        runs = []
        for name in (f"{t}-d3p", f"{t}-d3p-seed1", f"{t}-d3p-long", f"{t}-d3p/stage1", f"{t}-dppo"):
            m = _load(ROOT / "checkpoints" / name / "manifest.json")
            if m:
                p = m["provenance"]
                sw = (
                    "stage 1 only: the run's policy at its first switch"
                    if name.endswith("/stage1")
                    else "; ".join(
                        f"stage {x['to']} from iteration {x['iteration']}"
                        + (" (stage-1 budget, return below ζ1)" if x.get("reason") else "")
                        for x in p.get("stages", {}).get("switches", [])
                    )
                    or "—"
                )
                runs.append(f"| {name} | {p.get('iterations')} | {_fmt_min(p.get('wall_time_s'))} | {sw} | `{p.get('command', '')}` |")
        if runs:
            out += ["| run | iterations | wall time | stage switches | command |", "|---|---|---|---|---|", *runs, ""]
        for label, key, sampler in RL_ROWS:
            if sampler == "d3p" and (line := _nfe_where_line(base / key, ROOT / "checkpoints" / f"{t}-{key}", label)):
                out += [line, ""]
        held = [
            (label if sampler == "d3p" else f"{label} K = {sampler[6:]}", _episodes_file(base / key, sampler))
            for label, key, sampler in RL_ROWS
            if sums.get(key)
        ]
        if line := _hold_line(t, held):
            out += [line, ""]
        if points:
            png = base / "comparison.png"
            _plot_rl(t, points, png)
            out += [f"![{t}: success and return against NFE]({os.path.relpath(png, ROOT / 'docs')})", ""]
        trace = base / "trace" / "nfe_along_episode.png"
        if trace.exists():
            tr = _load(base / "trace" / "trace.json") or {}
            phases = ", ".join(f"{k} {v:.2f}" for k, v in tr.get("nfe_by_phase", {}).items())
            out += [f"NFE along one episode (seed {tr.get('seed')}; mean NFE by phase: {phases}):", ""]
            out += [f"![{t}: NFE along one episode]({os.path.relpath(trace, ROOT / 'docs')})", ""]
            more = [tr, *(_load(p) for p in sorted((base / "trace" / "seeds").glob("*/trace.json")))]
            if len(more) > 1:
                out += ["Mean NFE by phase over the traced episodes (`d3p-train trace --seed S`):", "", *_phase_rows(more), ""]
    return out


PAPER_RACC = {"lift": 2.56, "can": 2.70, "square": 2.47}


def _cells(summary: dict | None) -> dict[str, dict]:
    return (summary or {}).get("samplers", {})


def _mean_std(xs: list[float]) -> tuple[float, float]:
    import statistics

    return statistics.fmean(xs), (statistics.stdev(xs) if len(xs) > 1 else 0.0)


def _protocol_row(label: str, cells: list[dict], ref: list[dict | None]) -> list[str]:
    """One table row over the seeds' cells (empty when there are none)."""
    if not cells:
        return []
    succ = _mean_std([100 * c["success_rate"] for c in cells])
    ret = _mean_std([c["return_mean"] for c in cells])
    nfe = _mean_std([c["nfe_mean"] for c in cells])
    racc = [r["nfe_total"] / c["nfe_total"] for c, r in zip(cells, ref) if r and c["nfe_total"] and c["episodes"] == r["episodes"]]

    def pm(m: tuple[float, float], f: str, unit: str = "") -> str:  # no spread to show over one seed
        return f"{m[0]:{f}}{unit}" if len(cells) == 1 else f"{m[0]:{f}} ± {m[1]:{f}}{unit}"

    # r_acc needs the seed's own DPPO at K = 10; while one is missing, say over how many seeds it is
    if not racc:
        ra = "—"
    elif len(racc) < len(cells):
        ra = f"{_mean_std(racc)[0]:.2f} ({len(racc)} of {len(cells)} seeds)"
    else:
        ra = pm(_mean_std(racc), ".2f")
    return [f"| {label} | {nfe[0]:.2f} | {len(cells)} | {pm(succ, '.0f', '%')} | {pm(ret, '.1f')} | {ra} |"]


# D3P runs beside the protocol's, in results/rl/TASK/d3p-TAG-sSEED (checkpoint TASK-d3p-TAG-sSEED),
# compared with the same seed's equal-data DPPO on the untagged base.
VARIANT_LABELS = {"init3": "D3P, adaptor started at stride 3", "beta0": "D3P, β = 0 (no success term in eq. 5)"}


def _seeds(base: Path, prefix: str) -> list[int]:
    return sorted(
        int(d.name[len(prefix) :]) for d in base.glob(f"{prefix}*") if d.name[len(prefix) :].isdigit() and (d / "summary.json").exists()
    )


def _baseline_cells(base: Path, pre: str, seeds: list[int]) -> list[tuple[str, str, dict[int, dict]]]:
    """The paper's other baselines for a protocol base, derived from that seed's DPPO policy:
    consistency students (``cp-{pre}sSEED``, samplers cp:K) and Falcon (``falcon-{pre}sSEED``,
    samplers falcon:EPS). (row label, sampler, {seed: its cell}) in table order."""
    out: list[tuple[str, str, dict[int, dict]]] = []
    for kind in ("cp", "falcon"):
        per_seed = {sd: _cells(_load(base / f"{kind}-{pre}s{sd}" / "summary.json")) for sd in seeds}
        samplers = {s for cells in per_seed.values() for s in cells}

        def order(s: str) -> float:
            return float(s.split(":")[1])

        for s in sorted(samplers, key=order, reverse=kind == "falcon"):
            n = s.split(":")[1]
            label = (
                f"CP, {n} step{'s' if n != '1' else ''}"
                if kind == "cp"
                else f"Falcon ε = {n}" + (f", κ = {s.split(':')[2]}" if s.count(":") > 1 else "")
            )
            out.append((label, s, {sd: per_seed[sd][s] for sd in seeds if s in per_seed[sd]}))
    return out


def _protocol_bases(base: Path) -> list[str]:
    """The BC bases a task's protocol ran on, newest first: "" (the task's first base, untagged runs)
    and every tag with a ``protocol-bc-TAG`` folder (runs ``d3p-TAG-sSEED``, ``dppo-TAG-sSEED``)."""
    tags = sorted(d.name[len("protocol-bc-") :] for d in base.glob("protocol-bc-*") if d.is_dir())
    return [*tags, ""]


def _targets_line(label: str, task: str, ds: list[dict], at_k: dict[int, list[dict | None]]) -> str:
    nfe = _mean_std([c["nfe_mean"] for c in ds])[0]
    k = max(1, min(10, math.ceil(nfe)))
    line = f"{label}: mean NFE {nfe:.2f} (paper r_acc {PAPER_RACC[task]:.2f}), compared with DPPO at K = ⌈NFE⌉ = {k}."
    cells = at_k.get(k, [])
    if cells and all(cells):
        dr = _mean_std([c["return_mean"] for c in ds])[0] / _mean_std([c["return_mean"] for c in cells])[0] - 1
        dsucc = _mean_std([100 * c["success_rate"] for c in ds])[0] - _mean_std([100 * c["success_rate"] for c in cells])[0]
        line += f" Return {dr:+.1%} and success {dsucc:+.0f} points against it (target: ≥ +5% and ≥ 0)."
    elif cells:
        line += (
            f" Not compared yet: the equal-data DPPO cell at that K is missing for {sum(c is None for c in cells)} of {len(cells)} seeds."
        )
    return line


def _protocol_section() -> list[str]:
    """The equal-data comparison (scripts/pipelines/rl_protocol.sh): per task, BC base and training seed, D3P
    and a DPPO run from the same BC checkpoint with the same env steps; cells of 100 episodes; mean
    ± std over seeds, in the paper's format."""
    out: list[str] = []
    for t in TASKS:
        base = ROOT / "results" / "rl" / t
        for tag in _protocol_bases(base):
            block = _protocol_block(t, base, tag)
            if block and not out:
                out += ["## Equal-data comparison: D3P against DPPO and BC at fixed K, two seeds", ""]
                out += [
                    "Made by `scripts/pipelines/rl_protocol.sh TASK SEED ITERATIONS`: for each training seed a D3P run and a DPPO run",
                    "(fixed K = 10) from the same BC checkpoint with the same seed and the same environment steps;",
                    "every cell is 100 episodes on seeds 100000–100099. Success and return are mean ± std over the",
                    "training seeds; r_acc = Σ NFE of that seed's DPPO at K = 10 / Σ NFE of the row's policy (eq. 15).",
                    "Where a task's BC base changed after runs had been committed, each base has its own table, the",
                    "protocol's present base first; runs on a later base carry its tag (`d3p-TAG-sSEED`).",
                    "",
                ]
            out += block
    return out


def _protocol_block(t: str, base: Path, tag: str) -> list[str]:
    """One task's comparison on one BC base (``tag`` "" for the task's first base). D3P variants
    (``VARIANT_LABELS``, on the first base) get rows of their own."""
    pre = f"{tag}-" if tag else ""  # runs are MODE-{pre}sSEED
    seeds = _seeds(base, f"d3p-{pre}s")
    if not seeds:
        return []
    bc_dir = base / (f"protocol-bc-{tag}" if tag else "protocol-bc")
    dppo = {sd: _cells(_load(base / f"dppo-{pre}s{sd}" / "summary.json")) for sd in seeds}
    bc_summary = _load(bc_dir / "summary.json") or _load(bc_dir / "source.json") or {}
    bc = _cells(bc_summary)
    ks = sorted({int(k.split(":")[1]) for sd in seeds for k in dppo[sd]}, reverse=True)
    at_k = {k: [dppo[sd].get(f"fixed:{k}") for sd in seeds] for k in range(1, 11)}
    # (label, results/checkpoint tag, {seed: its D3P cell}); the protocol's own run first
    runs_d3p = [("D3P", pre, {sd: _cells(_load(base / f"d3p-{pre}s{sd}" / "summary.json")).get("d3p") for sd in seeds})]
    for vtag, label in VARIANT_LABELS.items() if not tag else ():
        vs = [sd for sd in _seeds(base, f"d3p-{vtag}-s") if sd in seeds]
        if vs:
            runs_d3p.append((label, f"{vtag}-", {sd: _cells(_load(base / f"d3p-{vtag}-s{sd}" / "summary.json")).get("d3p") for sd in vs}))
    # the base's name from its cells, or (before they exist) from the first D3P run's manifest
    first = _load(ROOT / "checkpoints" / f"{t}-d3p-{pre}s{seeds[0]}" / "manifest.json") or {}
    bc_name = Path(bc_summary.get("checkpoint") or first.get("provenance", {}).get("base", {}).get("checkpoint", "?")).name
    out = [f"### {t}" + (f", base {bc_name}" if bc_name != "?" else ""), ""]
    out += ["| policy | NFE | seeds | success | return | r_acc |", "|---|---|---|---|---|---|"]
    refs = [dppo[sd].get("fixed:10") for sd in seeds]
    for label, _, cells in runs_d3p:
        have = [sd for sd in cells if cells[sd]]
        out += _protocol_row(label, [cells[sd] for sd in have], [dppo[sd].get("fixed:10") for sd in have])
    baselines = _baseline_cells(base, pre, seeds)
    for label, _, cells in baselines:
        out += _protocol_row(label, list(cells.values()), [dppo[sd].get("fixed:10") for sd in cells])
    for k in ks:
        cells = [dppo[sd][f"fixed:{k}"] for sd in seeds if f"fixed:{k}" in dppo[sd]]
        out += _protocol_row(f"DPPO K = {k}", cells, [dppo[sd].get("fixed:10") for sd in seeds if f"fixed:{k}" in dppo[sd]])
    for k in sorted({*ks, *(int(k.split(":")[1]) for k in bc)}, reverse=True):
        if f"fixed:{k}" in bc:
            out += _protocol_row(f"BC K = {k}", [bc[f"fixed:{k}"]], [refs[0]])
    out.append("")
    for label, _, cells in runs_d3p:
        have = [sd for sd in cells if cells[sd]]
        if have:
            out += [
                _targets_line(label, t, [cells[sd] for sd in have], {k: [at_k[k][seeds.index(sd)] for sd in have] for k in at_k}),
                "",
            ]
    notes = []
    for label, rtag, cells in runs_d3p:
        for sd in cells:
            run = ROOT / "checkpoints" / f"{t}-d3p-{rtag}s{sd}"
            notes += [
                x
                for x in (
                    _stage3_line(run, f"{label}, seed {sd}"),
                    _nfe_where_line(base / f"d3p-{rtag}s{sd}", run, f"{label}, seed {sd}"),
                    _served_gap_line(run, f"{label}, seed {sd}"),
                )
                if x
            ]
    held = [(f"{label} seed {sd}", _episodes_file(base / f"d3p-{rtag}s{sd}", "d3p")) for label, rtag, cells in runs_d3p for sd in cells]
    held += [(f"DPPO K = {k} seed {sd}", _episodes_file(base / f"dppo-{pre}s{sd}", f"fixed:{k}")) for k in ks for sd in seeds]
    held += [
        (f"BC K = {k}", _episodes_file(bc_dir, f"fixed:{k}")) for k in sorted({*ks, *(int(k.split(":")[1]) for k in bc)}, reverse=True)
    ]
    notes.append(_hold_line(t, held))
    out += [x for n in notes if n for x in (n, "")]
    for label, rtag, cells in runs_d3p:
        for sd in cells:
            out += _phase_table(base / f"d3p-{rtag}s{sd}" / "trace", f"{t}-d3p-{rtag}s{sd}", f"{label}, seed {sd}")
    runs = []
    names = [f"{t}-d3p-{rtag}s{sd}" for _, rtag, cells in runs_d3p for sd in cells] + [f"{t}-dppo-{pre}s{sd}" for sd in seeds]
    for name in names:
        m = _load(ROOT / "checkpoints" / name / "manifest.json")
        if not m:
            continue
        p = m["provenance"]
        stages = p.get("stages", {})
        sw = "; ".join(f"stage {x['to']} from iteration {x['iteration']}" for x in stages.get("switches", [])) or "—"
        if stages.get("stopped"):
            st = stages["stopped"]
            sw += f"; stopped after iteration {st['iteration']}, NFE plateau ({st['nfe_mean_before']:.2f} → {st['nfe_mean_last']:.2f})"
        runs.append(
            f"| {name} | {p.get('iterations')} | {p.get('env_steps', 0):,} | {_fmt_min(p.get('wall_time_s'))} | "
            f"{p.get('env_steps_per_s') or '—'} | {sw} | `{p.get('command', '')}` |"
        )
    if runs:
        out += [
            "| run | iterations | env steps | wall time | env steps/s | stage switches | command |",
            "|---|---|---|---|---|---|---|",
        ]
        out += [*runs, ""]
    d3p_names = [f"{t}-d3p-{rtag}s{sd}" for _, rtag, cells in runs_d3p for sd in cells]
    tpng = base / (f"training-{tag}.png" if tag else "training.png")
    if _plot_training(d3p_names, f"{t}-", f"{t}: D3P over training (10-iteration rolling means)", tpng, window=10):
        out += [
            "Over training (each D3P run's `log.csv`): the correlation between the stride the adaptor took and its advantage "
            "for it (stage 2 on; near zero means the adaptor's signal does not say which stride was better where), and the "
            "NFE at inference on the rollout's observations.",
            "",
            f"![{t}: D3P over training]({os.path.relpath(tpng, ROOT / 'docs')})",
            "",
        ]
    png = base / (f"frontier-{tag}.png" if tag else "frontier.png")
    if any(dppo.values()) or bc:
        _plot_frontier(t, [(label, list(cells.values())) for label, _, cells in runs_d3p], dppo, bc, ks, png, baselines)
        out += [f"![{t}: the fixed-K frontier and D3P]({os.path.relpath(png, ROOT / 'docs')})", ""]
    return out


def _phase_table(traces: Path, checkpoint: str, label: str) -> list[str]:
    """Mean NFE by task phase over the episodes traced into ``traces/SEED/trace.json`` (`d3p-train trace --out DIR/SEED`)."""
    rows = [x for x in (_load(f) for f in sorted(traces.glob("*/trace.json"))) if x]
    if not rows:
        return []
    head = f"{label}, mean NFE by phase along traced episodes (`d3p-train trace --checkpoint checkpoints/{checkpoint} --seed S`):"
    return [head, "", *_phase_rows(rows), ""]


def _phase_rows(traces: list[dict]) -> list[str]:
    """A markdown table of mean NFE per task phase, one row per traced episode."""
    out = ["| seed | success | " + " | ".join(PHASES) + " | all |", "|---|---|" + "---|" * (len(PHASES) + 1)]
    for x in traces:
        ph = x.get("nfe_by_phase", {})
        cells = " | ".join(f"{ph[k]:.2f}" if k in ph else "—" for k in PHASES)
        out.append(f"| {x.get('seed')} | {'yes' if x.get('success') else 'no'} | {cells} | {x.get('nfe_mean', 0):.2f} |")
    return out


def _served_gap_line(run: Path, label: str) -> str:
    """The rollouts' success (η = 1, sampled strides) beside the served policy's (η = 0, the
    adaptor's mean stride) at the iterations where the trainer measured both (``eval_every``)."""
    rows = [r for r in _log_rows(run / "log.csv") if r.get("eval_success_rate")]
    if not rows:
        return ""
    pairs = ", ".join(
        f"it {r['iteration']}: {float(r['success_rate']):.2f} / {float(r['eval_success_rate']):.2f} at NFE {float(r['eval_nfe_mean']):.2f}"
        for r in rows
    )
    return f"{label}, success of the rollouts (η = 1) / of the served policy (η = 0, fixed seeds) during training: {pairs}."


def _nfe_where_line(results: Path, run: Path, label: str) -> str:
    """Where a D3P run spent its network evaluations over its evaluation episodes: the chunks before
    an episode's first success, those after it (the task holds while the episode runs to its
    horizon), and every chunk of the failed episodes."""
    path = _episodes_file(results, "d3p")
    m = _load(run / "manifest.json")
    if not path.exists() or not m:
        return ""
    chunk = m["spec"]["act_steps"]  # env steps per chunk: the chunk that holds a step is step // chunk
    pre: list[int] = []
    post: list[int] = []
    failed: list[int] = []
    fifths: list[list[int]] = [[] for _ in range(5)]  # the hold after the first success, in fifths of its length
    for line in path.read_text().splitlines():
        e = json.loads(line)
        if e["success"]:
            cut = e["first_success_step"] // chunk
            pre += e["nfe"][:cut]
            hold = e["nfe"][cut:]
            post += hold
            for i, n in enumerate(hold):
                fifths[i * 5 // len(hold)].append(n)
        else:
            failed += e["nfe"]

    def mean(xs: list[int]) -> str:
        return f"{sum(xs) / len(xs):.2f} ({len(xs):,} chunks)" if xs else "—"

    along = " / ".join(f"{sum(xs) / len(xs):.2f}" for xs in fifths if xs)
    failed_part = f"{mean(failed)} in the failed episodes" if failed else "no episode failed"
    return f"{label}, where it spends its NFE: {mean(pre)} before a success, {mean(post)} after it, {failed_part}" + (
        f"; after it, by fifth of the hold: {along}." if along else "."
    )


def _episodes_file(results: Path, sampler: str) -> Path:
    """A cell's per-episode file: sampler "fixed:10" -> episodes-fixed10.jsonl, "d3p" -> episodes-d3p.jsonl
    (d3p_training.evaluate's naming, kept import-free like PHASES)."""
    return results / f"episodes-{sampler.replace(':', '')}.jsonl"


def _hold_line(task: str, cells: list[tuple[str, Path]]) -> str:
    """Whether the hold after an episode's first success needs network evaluations: per cell, the
    share of the steps from the first success to the horizon that are still successes, averaged over
    the cell's successful episodes. Episodes run to the horizon and the reward is 1 per successful
    step, so that share is return / (horizon - first success step)."""
    horizon = HORIZONS[task]
    parts = []
    for label, path in cells:
        if not path.exists():
            continue
        kept = [
            e["return"] / (horizon - e["first_success_step"])
            for e in map(json.loads, path.read_text().splitlines())
            if e["success"] and e.get("first_success_step") is not None
        ]
        if kept:
            parts.append(f"{label} {sum(kept) / len(kept):.1%} (lowest {min(kept):.0%})")
    if not parts:
        return ""
    return "Steps after the first success that stay successful (mean and lowest over the successful episodes): " + "; ".join(parts) + "."


def _stage3_line(run: Path, label: str, window: int = 20) -> str:
    """Whether a D3P run reached stage 3 (mean NFE below ζ2) and, if not, how far off it was: the
    stochastic rollouts' NFE per iteration, its least-squares slope over the last ``window``
    iterations, and the iterations that slope would still need."""
    m, cfg = _load(run / "manifest.json"), _load(run / "rl_config.json")
    if not m or not cfg or not (run / "log.csv").exists():
        return ""
    switches = m["provenance"].get("stages", {}).get("switches", [])
    to3 = [x for x in switches if x["to"] == 3]
    if to3:
        return f"{label}: stage 3 from iteration {to3[0]['iteration']} (NFE {to3[0]['nfe_mean']:.2f} < ζ2 = {cfg['zeta2']:g})."
    rows = _log_rows(run / "log.csv")
    pts = [(int(r["iteration"]), float(r["nfe_mean"])) for r in rows if r["stage"] == "2"][-window:]
    if len(pts) < 2:
        return f"{label}: stage 3 not reached (ζ2 = {cfg['zeta2']:g})."
    xs, ys = [p[0] for p in pts], [p[1] for p in pts]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sum((x - mx) ** 2 for x in xs)
    need = f"about {(ys[-1] - cfg['zeta2']) / -slope:.0f} more iterations at that rate" if slope < 0 else "never at that rate"
    return (
        f"{label}: stage 3 **not reached** in {len(rows)} iterations: the rollouts' mean NFE was {ys[-1]:.2f} at the last "
        f"iteration against ζ2 = {cfg['zeta2']:g}, {'falling' if slope < 0 else 'rising'} {abs(slope):.3f} per iteration over the last {len(pts)} ({need})."
    )


def _label_axes(ax, ylabel: str) -> None:
    ax.set_xlabel("NFE per action")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def _finish(fig, axes, title: str, path: Path) -> None:
    import matplotlib.pyplot as plt

    # One legend for both panels, below them, so it never covers the points of the cheap end.
    handles, labels = axes[0].get_legend_handles_labels()
    ncol = 3
    rows = -(-len(labels) // ncol)
    fig.set_figheight(fig.get_figheight() + 0.25 * rows)
    fig.legend(handles, labels, loc="lower center", ncol=ncol, fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.075 * rows, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_frontier(
    task: str,
    d3p_runs: list[tuple[str, list[dict | None]]],
    dppo: dict[int, dict],
    bc: dict,
    ks: list[int],
    path: Path,
    baselines: list[tuple[str, str, dict[int, dict]]] | None = None,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, key, name, scale in ((axes[0], "success_rate", "success rate (%)", 100), (axes[1], "return_mean", "return", 1)):
        line = [(k, _mean_std([c[f"fixed:{k}"][key] * scale for c in dppo.values() if f"fixed:{k}" in c])[0]) for k in ks]
        ax.plot([k for k, _ in line], [v for _, v in line], "o-", color="C0", label="DPPO, fixed K (mean over seeds)")
        bl = [(k, bc[f"fixed:{k}"][key] * scale) for k in ks if f"fixed:{k}" in bc]
        if bl:
            ax.plot([k for k, _ in bl], [v for _, v in bl], "s--", color="C7", label="BC, fixed K")
        for kind, marker, color, what in (  # (not `name`: that is the axis's label)
            ("cp:", "^:", "C5", "CP (distilled from DPPO), K jumps"),
            ("falcon:", "v:", "C6", "Falcon on DPPO, ε swept"),
        ):
            pts = sorted(
                (_mean_std([c["nfe_mean"] for c in cells.values()])[0], _mean_std([c[key] * scale for c in cells.values()])[0])
                for _, s, cells in baselines or []
                if s.startswith(kind) and cells
            )
            if pts:
                ax.plot([x for x, _ in pts], [y for _, y in pts], marker, color=color, label=f"{what} (mean over seeds)")
        for j, (label, per_seed) in enumerate(d3p_runs):
            for i, c in enumerate(x for x in per_seed if x):
                ax.plot(
                    [c["nfe_mean"]],
                    [c[key] * scale],
                    "*P"[j % 2],
                    ms=13,
                    color=f"C{3 + j}",
                    label=f"{label}, one point per seed" if i == 0 else None,
                )
        _label_axes(ax, name)
    _finish(fig, axes, f"{task}: D3P against the fixed-step frontier (equal data)", path)


RUNS_BEGIN, RUNS_END = "<!-- runs:begin (scripts/tooling/make_results.py) -->", "<!-- runs:end -->"


def _rl_runs_table() -> list[str]:
    """Every committed RL run: command, wall time, environment steps and steps per second. Runs
    whose manifest predates the env-step count get it from log.csv (chunk steps × Ta)."""
    rows = ["| run | mode | iterations | env steps | wall time | env steps/s | command |", "|---|---|---|---|---|---|---|"]
    running = in_progress(ROOT / "checkpoints")
    dirs = sorted(d for d in (ROOT / "checkpoints").glob("**/manifest.json"))
    for man in dirs:
        m = _load(man)
        p = (m or {}).get("provenance", {})
        if p.get("stage") not in ("d3p", "dppo") or man.parent.name == "stage1":
            continue
        steps = p.get("env_steps")
        log = man.parent / "log.csv"
        if steps is None and log.exists():
            ta = m["spec"]["act_steps"]
            steps = sum(int(r.get("chunk_steps") or r["env_steps"]) * ta for r in _log_rows(log))
        wall = p.get("wall_time_s")
        rate = p.get("env_steps_per_s") or (round(steps / wall, 1) if steps and wall else None)
        name = man.parent.relative_to(ROOT / "checkpoints")
        iters = f"{p.get('iterations')} so far (in progress)" if str(name) in running else p.get("iterations")
        rows.append(f"| {name} | {p['stage']} | {iters} | {steps or 0:,} | {_fmt_min(wall)} | {rate or '—'} | `{p.get('command', '')}` |")
    return rows


def _write_runs_table() -> None:
    doc = ROOT / "docs" / "training.md"
    text = doc.read_text()
    if RUNS_BEGIN not in text or RUNS_END not in text:
        return
    head, rest = text.split(RUNS_BEGIN, 1)
    _, tail = rest.split(RUNS_END, 1)
    doc.write_text(head + RUNS_BEGIN + "\n" + "\n".join(_rl_runs_table()) + "\n" + RUNS_END + tail)


def _plot_rl(task: str, points: dict[str, list[tuple[float, float, float]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    style = {
        "DPPO": ("C0", "o-"),
        "BC": ("C7", "s--"),
        "D3P": ("C3", "*"),
        "D3P base": ("C1", "^:"),
        "D3P, longer run": ("C5", "P"),
        "D3P, seed 1": ("C6", "X"),
        "D3P longer run, base": ("C5", "v:"),
    }
    for ax, col, name in ((axes[0], 1, "success rate"), (axes[1], 2, "return")):
        for label, pts in points.items():
            pts = sorted(pts)
            color, marker = style.get(label, ("k", "o-"))
            xs, ys = [p[0] for p in pts], [p[col] for p in pts]
            ax.plot(xs, ys, marker, color=color, ms=14 if label.startswith("D3P,") or label == "D3P" else 5, label=label)
        _label_axes(ax, name)
    _finish(fig, axes, f"{task}: D3P against fixed-step DPPO and BC", path)


def _criticality_section() -> list[str]:
    """The perturbed-return study (``d3p-train criticality``): per task, the Monte-Carlo episodes by
    the phase of the perturbed step and D3P's chunks by phase, beside D_φ's prediction."""
    order = (*TASKS, "gate")
    found = [(d.name, _load(d / "summary.json")) for d in sorted((ROOT / "results" / "criticality").glob("*/"))]
    runs = sorted(((n, s) for n, s in found if s), key=lambda r: (order.index(r[1]["task"]) if r[1]["task"] in order else 99, r[0]))
    if not runs:
        return []
    out = ["## Which actions are crucial: the perturbed-return study", ""]
    out += [
        "One action of each expert episode perturbed by N(0, 0.1²) at a uniformly drawn step; J is the discounted",
        "return from that step on; D_φ(o, a) regresses J (docs/baselines.md). A low J or D_φ marks a crucial action.",
        "",
    ]
    for t, s in runs:
        d = s.get("d3p", {})
        out += [f"### {s['task']}: expert {s['expert']}, {s['episodes']} episodes" + (f"; D3P {d['checkpoint']}" if d else ""), ""]
        fit = s["predictor"]
        out.append(
            f"Expert success with the slip: {s['expert_success_rate']:.1%}. D_φ: held-out R² {fit['val_r2']:.2f} on "
            f"{fit['val_samples']} episodes. Wall time {_fmt_min(s.get('wall_time_s_this_run'))} (the last run of `{s['command']}`)."
        )
        out.append("")
        paired = any("return_drop_mean" in m for m in s["perturbed_return_by_phase"].values())
        head = "| phase of the slip | episodes | mean step | J | still succeeded |"
        if paired:
            head += " J lost to the slip | twin succeeded |"
        out += [head, "|" + "---|" * (head.count("|") - 1)]
        for p, m in s["perturbed_return_by_phase"].items():
            row = f"| {p} | {m['episodes']} | {m.get('step_mean', float('nan')):.0f} | {m['return_mean']:.1f} | {m.get('success_rate', float('nan')):.0%} |"
            if paired:
                row += f" {m['return_drop_mean']:.2f} | {m['success_unperturbed_rate']:.0%} |"
            out.append(row)
        out.append("")
        if d:
            rho = d["spearman_criticality_nfe"]
            out.append(
                f"D3P over {d['chunks']} chunks of {len(d['seeds'])} episodes (seeds {d['seeds'][0]}–{d['seeds'][-1]}): "
                f"Spearman ρ(criticality −D_φ, NFE) = {'n/a' if rho is None else f'{rho:+.2f}'} (positive: more steps where D_φ predicts less)."
            )
            out += ["", "| phase | chunks | D_φ mean | D3P NFE mean | ρ inside the phase |", "|---|---|---|---|---|"]
            for p, m in d["by_phase"].items():
                r = m.get("spearman_criticality_nfe")
                out.append(
                    f"| {p} | {m['chunks']} | {m['predicted_return_mean']:.1f} | {m['nfe_mean']:.2f} | {'n/a' if r is None else f'{r:+.2f}'} |"
                )
            if d.get("nfe_mean_before_success") is not None and d.get("nfe_mean_after_success") is not None:
                out += [
                    "",
                    f"D3P's mean NFE before the task is solved {d['nfe_mean_before_success']:.2f}, after {d['nfe_mean_after_success']:.2f}.",
                ]
            out += ["", f"![criticality {t}](../results/criticality/{t}/criticality.png)", ""]
    return out


GATE_RUNS = [  # (folder under results/rl/gate, what it is)
    ("bc-k10", "BC (gate-bc), 10 fixed steps"),
    ("bc-k1", "BC (gate-bc), 1 fixed step"),
    ("d3p-s0", "D3P, the paper's recipe (adaptor from 10 steps, std 0.6), base trained, 150 iterations"),
    ("d3p-s1", "D3P, the paper's recipe (adaptor from 10 steps, std 0.6), base trained, 150 iterations"),
    ("d3p-held-s0", "D3P, the allocation recipe (docs/training.md), base held, 600 iterations"),
    ("d3p-held-s1", "D3P, the allocation recipe (docs/training.md), base held, 600 iterations"),
    ("d3p-held-lr0-s0", "the same with the adaptor's learning rate at 0"),
    ("d3p-joint-s0", "D3P, the allocation recipe with the base trained, 600 iterations"),
    ("d3p-joint-s1", "D3P, the allocation recipe with the base trained, 600 iterations"),
    ("dppo-k1-s0", "DPPO, 1 fixed step, 600 iterations"),
    ("dppo-k10-s0", "DPPO, 10 fixed steps, 150 iterations"),
    ("d3p-held-const150-s0", "the allocation recipe stopped at 150 iterations"),
    ("d3p-held-const150-s1", "the allocation recipe stopped at 150 iterations"),
    ("d3p-held-warm150-s0", "the allocation recipe, adaptor warm-started from the action gap (ours), 150 iterations"),
    ("d3p-held-warm150-s1", "the allocation recipe, adaptor warm-started from the action gap (ours), 150 iterations"),
    ("d3p-held-warm600-s0", "the allocation recipe, adaptor warm-started from the action gap (ours), 600 iterations"),
    ("d3p-held-warm600-s1", "the allocation recipe, adaptor warm-started from the action gap (ours), 600 iterations"),
]


def _gate_section() -> list[str]:
    """The controlled task: what the allocations are worth, and what each adaptor learned."""
    base = ROOT / "results" / "rl" / "gate"
    probe = _load(base / "probes" / "signal-bc-heldout.json")
    if not probe:
        return []
    out = ["## The controlled task (gate): where the steps matter, and where the adaptor puts them", ""]
    out += [
        f"Allocations by phase on `{probe['checkpoint']}`, {probe['episodes']} episodes each (held-out seeds from {probe['seed']}), "
        "under the inference sampler (DDIM, η = 0) and the sampler RL rollouts use (η = 1, std floored at 0.1). "
        f"Command: `{probe['command']}`.",
        "",
        "| allocation | NFE | success (inference) | success (rollout sampler) |",
        "|---|---|---|---|",
    ]
    rows: dict[str, dict[str, dict]] = {}
    for r in probe["rows"]:
        rows.setdefault(r["allocation"], {})[r["sampler"]] = r
    for name, by in rows.items():
        inf, roll = by.get("inference"), by.get("rollout")
        nfe = (inf or roll)["nfe_mean"]
        out.append(
            f"| {name} | {nfe:.2f} | {inf['success_rate']:.1%} | {roll['success_rate']:.1%} |"
            if inf and roll
            else f"| {name} | {nfe:.2f} | | |"
        )
    phases = ["start", "approach", "turn", "exit", "goal"]
    table = []
    for run, what in GATE_RUNS:
        r = _load(base / run / "allocation-heldout.json")
        if not r:
            continue
        by = r["nfe_by_phase"]
        table.append(
            f"| {run} | {what} | {r['success_rate']:.0%} | {r['nfe_mean']:.2f} | "
            + " | ".join(f"{by[p]:.2f}" if p in by else "—" for p in phases)
            + f" | {r.get('critical_over_rest', float('nan')):.2f} |"
        )
    warm = _load(base / "probes" / "warm-start-only.json")
    for w in warm["rows"] if warm else []:
        a, by = w["allocation"], w["allocation"]["nfe_by_phase"]
        table.append(
            f"| warm start only | the action-gap warm start at budget {w['budget']}, no RL (`scripts/probes/warm_start_gate.py`) | "
            f"{a['success_rate']:.0%} | {a['nfe_mean']:.2f} | "
            + " | ".join(f"{by[p]:.2f}" if p in by else "—" for p in phases)
            + f" | {a.get('critical_over_rest', float('nan')):.2f} |"
        )
    if table:
        out += [
            "",
            "What each policy does, on 100 held-out episodes (seeds from 400000; `d3p-train rl` commands in each checkpoint's manifest, "
            "`scripts/probes/gate_oracle.py CKPT --sampler d3p` or `fixed:K` for these numbers). The critical phases are the start "
            "and the turn (`d3p_sim.gate.CRITICAL`); the ratio is their mean NFE over the other phases'.",
            "",
            "| run | what | success | NFE | " + " | ".join(phases) + " | critical / rest |",
            "|---|---|---|---|" + "---|" * len(phases) + "---|",
            *table,
        ]
    png = base / "training.png"
    if _plot_training(GATE_CURVES, "gate-", "gate: D3P over training", png):
        out += [
            "",
            "Over training (`log.csv` of each checkpoint, 20-iteration rolling means): the correlation between the stride taken and "
            "the adaptor's advantage for it, and the NFE at inference on the rollout's observations. The correlation stays near "
            "zero in the runs that allocate as well: one stride moves an episode's outcome by a few points, so the per-decision "
            "correlation is small even when the allocation is learned, and it does not tell the two kinds of run apart.",
            "",
            "![gate training](../results/rl/gate/training.png)",
        ]
    return out + [""]


HUMAN_BESIDE = {"lift": "lift", "can": "can", "square": "square-t"}  # the scripted frontier each human one is shown beside
HUMAN_TAGS = {  # demonstration versions under results/bc/<task>-<tag>, in the order they are shown
    "human": "v1: pauses and the late close recorded in the labels",
    "human-v2": "v2: pauses and the late close in execution only (`--idle executed`)",
    "human-v3": "v3 (Square only): v2 with wrong-way first turns executed and turned back (`--turn-fault-rate 0.3`)",
}


def _human_section() -> list[str]:
    """The BC fixed-K frontier on human-style demonstrations beside the scripted one, per task."""
    bc = ROOT / "results" / "bc"
    tasks = [t for t in TASKS if any(_load(bc / f"{t}-{tag}" / "summary.json") for tag in HUMAN_TAGS)]
    if not tasks:
        return []
    out = ["## Human-style demonstrations: the fixed-step frontier", ""]
    out += [
        "`collect --style human`: each episode draws a strategy the observation does not reveal (Lift: which pair of faces to "
        "grasp across; Can: a carrying arc toward the robot or upward; Square: which of the two grasps pi apart, where both fit, "
        "and which square orientation on the peg), a speed, pauses at phase changes and a late gripper close. BC with the "
        "recipe of the task's scripted base; 100 episodes per K on seeds 100000–100099, the same seeds in every column. "
        + " ".join(f"{tag} = {what}." for tag, what in HUMAN_TAGS.items()),
        "",
    ]
    for t in tasks:
        scripted = _load(bc / HUMAN_BESIDE[t] / "summary.json") or {"samplers": {}}
        versions = [(tag, s) for tag in HUMAN_TAGS if (s := _load(bc / f"{t}-{tag}" / "summary.json"))]
        out += [f"### {t}", ""]
        for tag, _ in versions:
            col = _load(ROOT / "results" / "collect" / f"{t}-{tag}.json")
            if col:
                drew = ", ".join(f"{k} {v}" for k, v in col.get("strategies_in_demos", {}).items())
                out += [
                    f"Demonstrations ({tag}): {col['demos']} kept of {col['attempts']} ({col['expert_success_rate']:.0%} expert "
                    f"success with noise), mean length {col['mean_length']:.0f} steps, {_fmt_min(col['wall_time_s'])}; strategies "
                    f"in the kept demos: {drew}. Command: `{col.get('command', '')}`.",
                    "",
                ]
        header = f"| K | scripted (`{scripted.get('checkpoint', '—')}`) | return |"
        header += "".join(f" {tag} (`{s['checkpoint']}`) | return |" for tag, s in versions)
        out += [header, "|---|" + "---|---|" * (1 + len(versions))]

        def cell(r: dict | None) -> str:
            return "— | —" if r is None else f"{r['successes']}/{r['episodes']} ({r['success_rate']:.0%}) | {r['return_mean']:.1f}"

        for k in (10, 5, 4, 3, 2, 1):
            cells = [cell(scripted["samplers"].get(f"fixed:{k}"))] + [cell(s["samplers"].get(f"fixed:{k}")) for _, s in versions]
            out.append(f"| {k} | " + " | ".join(cells) + " |")
        out += [""] + [f"Command ({tag}): `{s.get('command', '')}`" for tag, s in versions] + [""]
    return out


GATE_CURVES = [
    "gate-d3p-s0", "gate-d3p-s1", "gate-d3p-held-s0", "gate-d3p-held-s1", "gate-d3p-held-lr0-s0", "gate-d3p-joint-s0", "gate-d3p-joint-s1"
]  # fmt: skip


def _plot_training(names: list[str], prefix: str, title: str, path: Path, window: int = 20) -> bool:
    """Each D3P run's stride–advantage correlation and inference NFE over training (``window``-iteration
    rolling means of ``checkpoints/NAME/log.csv``; iterations where the adaptor does not learn, e.g. stage 1,
    have no correlation and are left out of that panel). False (and no file) when no run has a log."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [(n, _log_rows(ROOT / "checkpoints" / n / "log.csv")) for n in names]
    runs = [(n, rows) for n, rows in runs if rows]
    if not runs:
        return False
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for n, rows in runs:
        for ax, key in zip(axes, ("stride_adv_corr", "nfe_deterministic")):
            pts = [(int(r["iteration"]), float(r[key])) for r in rows if r.get(key) not in (None, "", "nan")]
            if not pts:
                continue
            it, v = np.array(pts).T
            w = min(window, len(v))
            smooth = np.convolve(v, np.ones(w) / w, mode="valid")
            ax.plot(it[w - 1 :], smooth, label=n.removeprefix(prefix))
    axes[0].axhline(0.0, color="0.5", lw=0.8)
    axes[0].set_ylabel("stride–advantage correlation")
    axes[1].set_ylabel("NFE at inference")
    for ax in axes:
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def main() -> None:
    out = [
        "# Results",
        "",
        "Generated by `scripts/tooling/make_results.py` from the JSON under `results/` and the checkpoint manifests.",
        "",
    ]
    out += ["Machine: 2 CPU cores, no GPU (the project's development and CI machine).", ""]

    out += ["## Scripted experts", "", "Clean experts (no action noise, no jitter), seeds 0..49:", ""]
    out += ["| task | success | wall time | command |", "|---|---|---|---|"]
    for t in TASKS:
        r = _load(ROOT / "results" / "experts" / f"{t}.json")
        if r:
            out.append(
                f"| {t} | {r['successes']}/{r['episodes']} ({r['success_rate']:.0%}) | {r['wall_time_s']:.0f} s | `{r['command']}` |"
            )
    out.append("")

    out += ["Demonstrations for behaviour cloning (action noise and waypoint jitter on, only successes kept):", ""]
    out += [
        "| task | demos kept | episodes run | expert success (noisy) | mean length | wall time | command |",
        "|---|---|---|---|---|---|---|",
    ]
    for t in TASKS:
        r = _load(ROOT / "results" / "collect" / f"{t}.json")
        if r:
            out.append(
                f"| {t} | {r['demos']} | {r['attempts']} | {r['expert_success_rate']:.0%} | {r['mean_length']:.0f} steps | {r['wall_time_s']:.0f} s | `{r['command']}` |"
            )
    out += ["", "(Collection runs episodes in batches and stops at the 100th success; extra successes of the last batch are dropped.)", ""]

    out += [
        "## Behaviour cloning",
        "",
        "| checkpoint | demos | width | iterations | final loss | BC wall time | command |",
        "|---|---|---|---|---|---|---|",
    ]
    for ckpt in sorted((ROOT / "checkpoints").iterdir()):
        m = _load(ckpt / "manifest.json")
        if not m or m["provenance"].get("stage") != "bc":
            continue
        p = m["provenance"]
        log = _log_rows(ckpt / "log.csv")
        loss = log[-1]["loss"] if log else "—"
        out.append(
            f"| {ckpt.name} | {p['dataset']['episodes']} | {m['network']['hidden_dim']} | {p['iterations']} | {loss} | "
            f"{_fmt_min(p['wall_time_s'])} | `{p['command']}` |"
        )
    out.append("")

    out += ["## BC policies at fixed step counts", ""]
    out += [
        "Success = the task reached its success state at least once; return = steps spent in success "
        "(episodes run to the horizon, as in the paper); first success = mean env step of the first success "
        "over successful episodes; NFE = base-network evaluations per action chunk. Same initial states "
        "(seeds) for every K.",
        "",
    ]
    runs = [t for t in TASKS if (ROOT / "results" / "bc" / t).is_dir()]
    runs += sorted(p.name for p in (ROOT / "results" / "bc").iterdir() if p.is_dir() and p.name not in TASKS)
    for t in runs:
        s = _load(ROOT / "results" / "bc" / t / "summary.json")
        if not s:
            out += [f"### {t}", "", "No summary (evaluation not finished); see the episode files in the folder.", ""]
            continue
        out += [
            f"### {t}",
            "",
            f"`{s['checkpoint']}` (weights sha256 `{s['checkpoint_sha256'][:12]}…`), {s['episodes_per_sampler']} episodes per K, seeds {s['seeds'][0]}–{s['seeds'][1]}.",
            "",
        ]
        out += ["| K | success | return (mean ± std) | first success step | NFE (mean ± std) |", "|---|---|---|---|---|"]
        for name, r in sorted(s["samplers"].items(), key=lambda kv: -kv[1]["nfe_mean"]):
            first = "—" if r["first_success_step_mean"] is None else f"{r['first_success_step_mean']:.1f}"
            out.append(
                f"| {name.split(':')[-1]} | {r['successes']}/{r['episodes']} ({r['success_rate']:.0%}) | "
                f"{r['return_mean']:.1f} ± {r['return_std']:.1f} | {first} | {r['nfe_mean']:.2f} ± {r['nfe_std']:.2f} |"
            )
        cmd = s.get("command", "")
        out += [
            "",
            f"Command: `{cmd}`  ",
            _eval_wall(s),
            "",
        ]
        out += [f"![{t}](../results/bc/{t}/plot.png)", ""]

    out += _human_section()
    out += _protocol_section()
    out += _rl_section()
    out += _criticality_section()
    out += _gate_section()
    b = _load(ROOT / "results" / "bench" / "forward.json")
    if b:
        meta = b["meta"]
        out += ["## Compute floor: network forward time", ""]
        out += [
            f"`benchmarks/forward.py`, {meta['device']}, {meta['threads']} thread(s), median of {meta['repeats']} runs × {meta['inner']} forwards. "
            f"Parameters: base {b['parameters']['base']:,}, adaptor {b['parameters']['adaptor']:,} (1/{b['parameters']['base'] / b['parameters']['adaptor']:.0f}).",
            "",
        ]
        out += ["| net | batch | median ms | p10 | p90 | µs per row |", "|---|---|---|---|---|---|"]
        for r in b["rows"]:
            out.append(
                f"| {r['net']} | {r['batch']} | {r['median_ms']:.3f} | {r['p10_ms']:.3f} | {r['p90_ms']:.3f} | {r['median_us_per_row']:.1f} |"
            )
        out += ["", f"Command: `{meta.get('command', 'python benchmarks/forward.py')}`", ""]

    lat = _load(ROOT / "results" / "serving" / "latency.json")
    thr = _load(ROOT / "results" / "serving" / "throughput.json")
    ovl = _load(ROOT / "results" / "serving" / "overload.json")
    if lat or thr or ovl:
        out += [
            "## Serving",
            "",
            "`benchmarks/serving.py`: a `d3p-server` process with the bundled policies on loopback; client and server share the 2 cores.",
            "",
        ]
    if lat:
        out += [
            f"### One client: latency against the compute floor (median of {lat['repeats']} runs × {lat['calls_per_repeat']} calls)",
            "",
        ]
        out += [f"Compute floor: NFE × {lat['step_floor_ms']:.3f} ms (one batch-1 forward + DDIM step, in-process, one thread).", ""]
        echo = lat.get("echo_rtt_ms_p50")
        if echo:
            out += [
                f"Each transport's own round trip, measured in the same run (the request's bytes to an echo server on the same library and "
                f"event loop): gRPC {echo['grpc']:.2f} ms, HTTP {echo['http']:.2f} ms p50. The target of issue 10 is p50 − floor ≤ that + 0.2 ms.",
                "",
            ]
        out += [
            "| transport | mode | NFE | p50 ms | p99 ms | server p50 ms | floor ms | p50 − floor ms | p50 − floor − echo ms | empty call p50 ms |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in lat["rows"]:
            empty = f"{r['empty_call_ms_p50']:.2f}" if "empty_call_ms_p50" in r else "—"
            over = f"{r['overhead_over_echo_ms_p50']:.2f}" if "overhead_over_echo_ms_p50" in r else "—"
            out.append(
                f"| {r['transport']} | {r['mode']} | {r['nfe_mean']:.1f} | {r['latency_ms_p50']:.2f} | {r['latency_ms_p99']:.2f} | "
                f"{r['server_ms_p50']:.2f} | {r['compute_floor_ms']:.2f} | {r['overhead_ms_p50']:.2f} | {over} | {empty} |"
            )
        out += ["", f"Command: `{lat['meta']['command']}`", ""]
    if thr:
        runs = thr.get("runs", 1)
        out += [f"### Closed-loop clients, back to back, fixed-10 ({thr['duration_s']:.0f} s per point, median of {runs} run(s))", ""]
        out += ["| clients | batched req/s | batched p99 ms | unbatched req/s | unbatched p99 ms | ratio |", "|---|---|---|---|---|---|"]
        by = {(r["batching"], r["clients"]): r for r in thr["rows"]}

        def ratio(n: int, b: dict, u: dict) -> str:
            per = thr.get("ratio_by_clients", {}).get(str(n))
            if per is None:
                return f"{b['throughput_rps'] / u['throughput_rps']:.2f}×"
            return f"{per['median']:.2f}× (runs: {', '.join(f'{x:.2f}' for x in per['per_run'])})"

        for n in sorted({r["clients"] for r in thr["rows"]}):
            b, u = by.get(("continuous", n)), by.get(("off", n))
            if b and u:
                out.append(
                    f"| {n} | {b['throughput_rps']:.0f} | {b['latency_ms_p99']:.1f} | {u['throughput_rps']:.0f} | {u['latency_ms_p99']:.1f} | {ratio(n, b, u)} |"
                )
        shares = thr.get("share_of_ceiling_by_clients")
        if shares:
            ceil = ", ".join(f"{c:.0f}" for c in thr["ceiling_runs"])
            parts = [f"{n} clients {v['median']:.0%} (runs {', '.join(f'{x:.0%}' for x in v['per_run'])})" for n, v in shares.items()]
            out += [
                "",
                f"Batched throughput as a share of each run's ceiling (fixed-10 chains at batch 64 in-process: {ceil} req/s): {'; '.join(parts)}.",
            ]
        out += ["", f"Command: `{thr['meta']['command']}`", ""]
    if ovl:
        out += [
            f"### Overload: Poisson arrivals at {ovl['offered_rps']:.0f} req/s (2× the best batched throughput), from d3p-loadtest open",
            "",
        ]
        out += [
            "| round | sent | answered | rejected | deadline | errors | admitted p50 ms | admitted p99 ms | server-side p99 ms |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for i, r in enumerate(ovl["rounds"]):
            out.append(
                f"| {i + 1} | {r['sent']} | {r['answered']} | {r['rejected']} | {r['deadline_exceeded']} | {r['errors']} | "
                f"{r['latency_ms_p50']:.1f} | {r['latency_ms_p99']:.1f} | {r['server_ms_p99']:.1f} |"
            )
        rss = " → ".join(f"{m:.1f}" for m in ovl["server_rss_mb"])
        out += ["", f"Server resident memory (MB, frontend and engine process), before the first round and after each: {rss}.", ""]
    slo = _load(ROOT / "results" / "serving" / "overload_slo.json")
    if slo:
        peak = slo["peak"] or {}
        out += [
            f"### Overload with a latency objective: d3p (`lift`), `--slo-p99-ms {slo['slo_p99_ms']:g}`, Poisson arrivals offered at {slo['offered_rps']:.0f} req/s",
            "",
            f"Peak on the same server, 64 closed-loop SDK clients: {slo['peak_rps']:.0f} req/s (p99 {peak.get('latency_ms_p99', float('nan')):.1f} ms, "
            f"NFE mean {peak.get('nfe_mean', float('nan')):.2f}). The Python generator cannot send at the offered rate: 'sent / wall' is what it reached. "
            "Client-side percentiles include its own lag, so the objective is checked on the server-side latency (arrival at the frontend to the chunk).",
            "",
            "| round | sent | sent / wall (req/s) | answered | goodput req/s | rejected | server-side p50 ms | server-side p99 ms | NFE mean | answers capped |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for i, r in enumerate(slo["rounds"]):
            out.append(
                f"| {i + 1} | {r['sent']} | {r['sent'] / r['wall_s']:.0f} | {r['answered']} | {r['throughput_rps']:.0f} | {r['rejected']} | "
                f"{r['server_ms_p50']:.1f} | {r['server_ms_p99']:.1f} | {r['nfe_mean']:.2f} | {r['nfe_cap_share']:.0%} |"
            )
        cap = slo["nfe_cap_gauge_samples"]
        out += ["", f"`d3p_nfe_cap` sampled from `/metrics` every 0.25 s during the rounds: nonzero in {cap['nonzero']} of {cap['count']} samples, lowest {cap['min_nonzero']:.0f}.",
                "", f"Command: `{slo['meta']['command']}`", ""]  # fmt: skip

    h2 = _load(ROOT / "results" / "serving" / "grpc_load.json")
    if h2:
        m = h2["meta"]
        out += [
            f"### Compiled load generator: h2load, {m['connections']} closed-loop connections ({m['duration_s']:.0f} s per point, median of {m['runs']} runs)",
            "",
            f"Ceiling: fixed-10 chains at batch 64 in-process, measured in each run ({', '.join(f'{c:.0f}' for c in h2['ceiling_runs'])} req/s: "
            f"this machine's speed drifts). The share of the ceiling is the median of each run's rate over that run's ceiling."
            + (
                f" The transport's own floor, a grpc.aio echo of the same frame: {h2['echo_rps']:.0f} req/s (median)."
                if "echo_rps" in h2
                else ""
            ),
            "",
            "| mode | req/s | share of the ceiling | runs | mean latency (ms) | p99 latency (ms) | frontend CPU / request (ms) | engine CPU / request (ms) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in h2["rows"]:
            p99 = r.get("latency_p99_ms_median")
            out.append(
                f"| {r['mode']} | {r['rps_median']:.0f} | {r['share_of_ceiling']:.0%} | {', '.join(f'{x:.0f}' for x in r['rps_runs'])} "
                f"| {r['latency_mean_ms_median']:.1f} | {'—' if p99 is None else f'{p99:.1f}'} | {r['frontend_cpu_ms_per_request']:.3f} | {r['engine_cpu_ms_per_request']:.3f} |"
            )
        ratios = h2.get("d3p_over_fixed_runs") or []
        if ratios:
            out += ["", f"d3p / fixed-10 throughput, per run: {', '.join(f'{x:.2f}×' for x in ratios)}."]
        out += ["", f"Command: `{m['command']}`", ""]

    sdk = _load(ROOT / "results" / "serving" / "sdk_cost.json")
    if sdk:
        m = sdk["meta"]
        out += [
            f"### Client CPU per call (`benchmarks/sdk_cost.py`, median of {m['runs']} runs × {m['calls']} calls, against an echo server in another process)",
            "",
            "| variant | client CPU per call (ms) | runs |",
            "|---|---|---|",
        ]
        for r in sdk["rows"]:
            out.append(f"| {r['variant']} | {r['cpu_ms_per_call_median']:.3f} | {', '.join(f'{x:.3f}' for x in r['runs'])} |")
        out += ["", f"Command: `{m['command']}`", ""]

    out += [
        "## The lab notebook",
        "",
        "What each number above took, what was tried and dropped, and why the results are what they are, in the",
        "order it was found: [`results-notes.md`](results-notes.md).",
        "",
    ]
    (ROOT / "docs" / "results.md").write_text("\n".join(out) + "\n")
    print(f"wrote {ROOT / 'docs' / 'results.md'}")
    _write_runs_table()


if __name__ == "__main__":
    main()
