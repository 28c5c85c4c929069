"""results.md and the figures of a `navcmpo reproduce` run, from its results.json document (navcmpo.reproduce).

    write_figures(out, doc) -> {figure: file name}     fig_steps.png, fig_eta.png, fig_latency.png
    write_markdown(path, doc) -> path                   the tables, the figures, the command, budget, machine, commit

A difference is called "better" only where its 95% interval excludes 0; the tables give the interval and the
paired counts either way.
"""

from __future__ import annotations

from pathlib import Path

from navcmpo.eval.results import table_rows

NAV = "navcmp"
# The paper's average SR / SPL (%) and latency (ms) on its own benchmark (Tables I and II; flownav appears in
# Table II only, whose ablations are of navcmpo): a reference for the order, not for the level.
PAPER = {"navdp": "68.3 / 60.3, 85 ms", "mp1": "59.1 / 53.2, 30 ms", "navcmp": "69.2 / 62.2, 60 ms",
         "flownav": "51.0 / 46.8 (Table II)", "navcmpo": "74.7 / 65.1, 60 ms"}
PAPER_ABLATIONS = {"navcmp-noopp": "64.5 (w/o OPP, of navcmpo's 73.5)", "navcmp-nocgtr": "60.0 (w/o CGTR)",
                   "navcmp": "66.0 (w/o RFT, Table II)", "navcmpo": "73.5 (Table II; 74.7 in Table I)",
                   "navcmpo-nobc": "73.5 (w/o BC Loss)", "navcmpo-nocritic": "72.5 (w/o CriUp)"}


def verdict(c: dict) -> str:
    """'A better' / 'B better' where the interval of A - B excludes 0, else 'not distinguishable'."""
    if c["lo"] > 0:
        return f"{c['a']} better"
    if c["hi"] < 0:
        return f"{c['b']} better"
    return "not distinguishable"


def _latency(doc: dict) -> dict[str, float]:
    """{cell: profile median ms} for every cell whose evaluation has a profile entry (an alias: its owner's)."""
    ms = {p["name"]: p["median_ms"] for p in (doc.get("profile") or {}).get("policies", [])}
    return {name: ms[c["owner"]] for name, c in doc["cells"].items() if c["owner"] in ms}


def _sweep_series(doc: dict, param: str, key: str = "sr", latency: bool = False) -> tuple[list, dict]:
    sweep, lat = doc["tables"]["sweeps"][param], _latency(doc)
    cells = doc["cells"]
    value = (lambda n: lat.get(n)) if latency else (lambda n: cells[n]["summary"]["average"][key])  # noqa: E731
    return sweep["values"], {label: [value(n) for n in names] for label, names in sweep["series"].items()}


def write_figures(out: str | Path, doc: dict) -> dict[str, str]:
    """The sweep and quality-latency figures that the run has data for; {name: file name under out}."""
    from navcmpo.eval.plots import plot_quality_latency, plot_sweep

    out, figures = Path(out), {}
    sweeps, lat, cells = doc["tables"]["sweeps"], _latency(doc), doc["cells"]
    episodes = f"{cells[doc['tables']['main'][0]]['summary']['average']['episodes']} episodes"
    if "steps" in sweeps:
        xs, series = _sweep_series(doc, "steps")
        latency = _sweep_series(doc, "steps", latency=True)[1] if lat else None
        plot_sweep(out / "fig_steps.png", xs, series, xlabel="MeanFlow steps", latency=latency,
                   title=f"navcmp: SR against sampling steps, with and without CGTR ({episodes} each)")
        figures["steps"] = "fig_steps.png"
    if "eta" in sweeps:
        xs, sr = _sweep_series(doc, "eta")
        spl = _sweep_series(doc, "eta", "spl")[1]
        plot_sweep(out / "fig_eta.png", xs, {"SR": sr["CGTR"], "SPL": spl["CGTR"]}, xlabel="CGTR step eta",
                   ylabel="%", title=f"navcmp: SR and SPL against eta (0 = CGTR off; {episodes} each)")
        figures["eta"] = "fig_eta.png"
    learned = [n for n in doc["tables"]["main"] if n in lat]
    if learned:
        points = [{"label": n, "ms": lat[n], "sr": cells[n]["summary"]["average"]["sr"],
                   "ci": cells[n]["summary"]["average"]["sr_ci95"]} for n in learned]
        curves = {}
        if "steps" in sweeps:
            for label, names in sweeps["steps"]["series"].items():
                curves[f"navcmp steps {', '.join(f'{v:g}' for v in sweeps['steps']['values'])} {label}"] = [
                    (lat[n], cells[n]["summary"]["average"]["sr"]) for n in names if n in lat]
        plot_quality_latency(out / "fig_latency.png", points, curves,
                             title=f"SR against planning latency ({episodes} each, latency from the run's profile)")
        figures["latency"] = "fig_latency.png"
    return figures


def _md(header: list, rows: list[list]) -> list[str]:
    return ["| " + " | ".join(map(str, header)) + " |", "|" + "|".join("---" for _ in header) + "|",
            *("| " + " | ".join(map(str, r)) + " |" for r in rows)]


def _pts(x: float) -> str:
    return f"{100 * x:+.1f}"


def _diff_cells(c: dict) -> list[str]:
    return [_pts(c["diff"]), f"[{_pts(c['lo'])}, {_pts(c['hi'])}]", f"{c['only_a']} / {c['only_b']}", verdict(c)]


def _summary_rows(doc: dict, names: list[str], labels: dict[str, str] | None = None) -> tuple[list, list]:
    """table_rows of the cells `names` with the profile's planning latency in the last column."""
    cells, lat = doc["cells"], _latency(doc)
    labels = labels or {}
    header, rows = table_rows([{**cells[n]["summary"], "label": labels.get(n, n)} for n in names])
    header[-1] = "Planning (ms)"
    for name, row in zip(names, rows):
        row[-1] = f"{lat[name]:.1f}" if name in lat else "-"
    return header, rows


def _label(cell: dict, name: str) -> str:
    """A main-table row name with how it plans, e.g. `navdp (10 steps)`, `navcmp (2 steps, CGTR)`."""
    s = cell["summary"]["settings"]
    if not cell["learned"]:
        return name
    return f"{name} ({_n(s['steps'], 'step')}{', CGTR' if s.get('cgtr') else ''})"


def _n(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def _profiled(doc: dict) -> str:
    """How the profile timed: device, threads, repeats (each row plans with its own steps and candidates)."""
    p = doc.get("profile")
    if not p:
        return "none was run"
    return (f"{p['device_name']}, {_n(p['threads'], 'thread')}, batch {p['batch']}, median of {p['repeats']} "
            "interleaved repeats, each row with its own steps and candidates")


def _rounds(r: dict) -> str:
    return f"{_n(r['rounds'], 'DAgger round')} of {_n(r['round_episodes'], 'episode')}"


def _main(doc: dict, comparisons: dict) -> list[str]:
    r, names, cells = doc["recipe"], doc["tables"]["main"], doc["cells"]
    header, rows = _summary_rows(doc, names, {n: _label(cells[n], n) for n in names})
    header.append("Paper avg SR / SPL")
    for name, row in zip(names, rows):
        row.append(PAPER.get(name, "-"))
    rounds = f"{_rounds(r)} x {r['round_iters']} iterations"
    lines = ["### Main table (the paper's Table I analogue)", "",
             f"Matched budget: every method is trained on the same expert data ({r['expert_episodes']} episodes), "
             f"for the same number of iterations ({r['iters']} from scratch, then {rounds}: "
             f"{r['iters'] + r['rounds'] * r['round_iters']} in all) and with the same DAgger rounds, each round "
             "aggregating episodes driven by the method's own latest checkpoint and labelled by the expert. Every "
             f"row runs the same {r['eval_episodes_per_family']} benchmark episodes per family "
             f"({', '.join(r['eval_families'])}; seed {r['eval_seed']}, {r['robot']}). SR and SPL in %, the SR's "
             "Wilson 95% interval, episodes that ended stuck, planning latency = median wall time of one planning "
             f"step in the run's profile ({_profiled(doc)}). No setting was chosen on these episodes: every planner "
             "runs the preset's settings. The paper's column is its own benchmark: compare orders, not levels.", "",
             *_md(header, rows), ""]
    pairs = [comparisons[(NAV, n)] for n in names if (NAV, n) in comparisons]  # the methods and straight
    if pairs:
        lines += [f"{NAV} against each row, over the same episodes (difference of SR in points, 95% interval of "
                  "benchmarks/compare_runs.py: Newcombe's, conservative for paired episodes; 'better' only where "
                  "it excludes 0):", "",
                  *_md(["Method", "SR %", f"{NAV} - method", "95% interval", f"only {NAV} / only method", "verdict"],
                       [[c["b"], f"{100 * c['sr_b']:.1f}", *_diff_cells(c)] for c in pairs]), ""]
    sr = {n: cells[n]["summary"]["average"]["sr"] for n in names if cells[n]["learned"]}
    here = ", ".join(f"{n} {100 * sr[n]:.1f}" for n in sorted(sr, key=lambda n: -sr[n]))
    paper = ", ".join(f"{n} {PAPER[n].split(' /')[0]}" for n in ("navcmp", "navdp", "mp1", "flownav") if n in sr)
    lines += [f"Average SR, highest first, here: {here}; in the paper: {paper} (which differences are more than "
              "chance: the verdicts above).", ""]
    return lines


def _ablations(doc: dict, key: str, title: str) -> list[str]:
    """The rows of tables[key] (variant, what), each with its comparison against its base (navcmp; navcmpo)."""
    rows_of = doc["tables"][key]
    if not rows_of:
        return []
    names = [n for n, _ in rows_of]
    against = {c["a"]: c for c in doc["comparisons"] if c["a"] in names}
    header, rows = _summary_rows(doc, names)
    first = header.index("Average SR / SPL")  # the summary's columns from the average on, whichever follow it
    out_rows = []
    for (name, what), row in zip(rows_of, rows):
        c = against.get(name)
        out_rows.append([name, what, *row[first:], c["b"] if c else "-", *(_diff_cells(c) if c else ["-"] * 4),
                         PAPER_ABLATIONS.get(name.removesuffix(f"-{doc['recipe'].get('stage2_robot')}"), "-")])
    return [f"### {title}", "", *_md(["Variant", "What", *header[first:], "against", "SR diff (points)",
                                      "95% interval", "only variant / only other", "verdict", "Paper avg SR"],
                                     out_rows), ""]


def _sweep_md(doc: dict) -> list[str]:
    sweeps, lat, cells = doc["tables"]["sweeps"], _latency(doc), doc["cells"]
    lines = []
    if "steps" in sweeps:
        labels = list(sweeps["steps"]["series"])
        header = ["steps", *(f"SR % {lb}" for lb in labels), *(f"planning ms {lb}" for lb in labels)]
        rows = []
        for i, v in enumerate(sweeps["steps"]["values"]):
            names = [sweeps["steps"]["series"][lb][i] for lb in labels]
            rows.append([f"{v:g}", *(f"{100 * cells[n]['summary']['average']['sr']:.1f}" for n in names),
                         *(f"{lat[n]:.1f}" if n in lat else "-" for n in names)])
        lines += ["SR against navcmp's MeanFlow steps, with and without CGTR (same checkpoint and episodes):", "",
                  *_md(header, rows), ""]
    if "eta" in sweeps:
        rows = []
        for v, n in zip(sweeps["eta"]["values"], sweeps["eta"]["series"]["CGTR"]):
            avg = cells[n]["summary"]["average"]
            rows.append([f"{v:g}", f"{100 * avg['sr']:.1f}", f"{100 * avg['spl']:.1f}",
                         f"{lat[n]:.1f}" if n in lat else "-", cells[n]["owner"]])
        lines += ["SR against the CGTR step eta (0 plans exactly as CGTR off, so it is that run):", "",
                  *_md(["eta", "SR %", "SPL %", "planning ms", "evaluation"], rows), ""]
    return lines


def _figures_md(doc: dict) -> list[str]:
    what = {"steps": "SR (left) and planning latency (right) against navcmp's MeanFlow steps, with and without CGTR",
            "eta": "SR and SPL against the CGTR step eta",
            "latency": "SR (with its 95% interval) against planning latency for every method; dashed: navcmp's "
                       "steps sweep"}
    return [line for key, name in doc["figures"].items() for line in (f"![{what[key]}]({name})", "", f"*{what[key]}.*", "")]


def _header(doc: dict) -> list[str]:
    m, r = doc["machine"], doc["recipe"]
    budget = doc["budget"] if doc["budget"].startswith("preset") else f"{doc['budget']} (preset {doc['preset']})"
    stage2 = (f"; Stage 2 rows: `train stage2` on {r['stage2_robot']}, {r['stage2_iters']} PPO iterations each"
              if r.get("stage2_robot") else "")
    return ["## Reproducing the paper's tables (`navcmpo reproduce`)", "",
            f"- Command: `{doc['command'] or 'navcmpo reproduce'}`",
            f"- Budget: {budget}: {r['expert_episodes']} expert episodes, {r['iters']} Stage 1 iterations, "
            f"{_rounds(r)} x {r['round_iters']} iterations per method{stage2}",
            f"- Machine: {m['cpu']}, {m['cores']} cores{', GPU ' + m['gpu'] if m.get('gpu') else ''}; "
            f"{m['platform']}; torch {m['torch']}, Python {m['python']}",
            f"- Commit: {doc['commit']}; {doc['created']}; this run's wall time {doc['minutes']:.1f} min (a "
            "resumed run counts its own part)", ""]


def _times_md(doc: dict) -> list[str]:
    rows = [[step, f"{sec / 60:.1f}"] for step, sec in doc["seconds"].items()]
    return ["Minutes per step in this run (a kept step counts the check only):", "", *_md(["step", "min"], rows), ""]


def write_markdown(path: str | Path, doc: dict) -> Path:
    """results.md: header, main table, ablations, sweeps, figures, Stage 2, minutes per step, the files."""
    comparisons = {(c["a"], c["b"]): c for c in doc["comparisons"]}
    lines = [*_header(doc), *_main(doc, comparisons),
             *_ablations(doc, "ablations",
                         "Ablations (the paper's Table II analogue): each against navcmp on the same episodes"),
             *(["### Quality and latency", "", *_sweep_md(doc), *_figures_md(doc)]
               if doc["tables"]["sweeps"] or doc["figures"] else []),
             *_ablations(doc, "stage2",
                         "Stage 2 on the adaptation robot: navcmpo against Stage 1, its ablations against navcmpo"),
             *_times_md(doc),
             "Every number above is in results.json (navcmpo.reproduce v1) and each row's episodes in its "
             "eval_<row>.h5 (`python benchmarks/compare_runs.py A.h5 B.h5` pairs any two).", ""]
    path = Path(path)
    path.write_text("\n".join(lines))
    return path
