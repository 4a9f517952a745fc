"""``safe-nav``: the comparison (Table I), figures, single evaluations and parameter sweeps.

Sub-commands::

    safe-nav compare  [--episodes 100] [--seed 0] [--out results] [--methods ...] [--envs ...] [--quick]
                      [--scenario nominal|disturbed|mismatch|noisy|all ...] [--from-records [--accept-skipped]]
    safe-nav figures  [--results results] [--quick] [--accept-skipped]
    safe-nav evaluate --env ID --agent NAME [--cbf | --hocbf] [--shielded] [--episodes N] [--seed S] [--out FILE]
    safe-nav sweep    --env ID --method NAME --param P --values V1,V2,... [--episodes N] [--seed S] [--out DIR]
                      [--scenario NAME]
    safe-nav scaling  [--env ID] [--values 1,2,4] [--methods GMPC,MPPI,...] [--episodes N] [--no-ladder]
                      [--overrides GMPC.horizon=40,...] [--out results/scaling] [--quick]

Every long run shows a progress bar and streams per-episode records to JSON
Lines as episodes finish, so an interrupted run resumes where it stopped when
started again with the same output folder. Records carry their identity
(:mod:`agents.harness.records`): a records file without its ``.meta.json`` sidecar,
or whose sidecar names another run (method, task, settings), is refused (exit status 2,
naming the file and what differs) unless ``--adopt-records``; a line that is not a valid
record is named by file, line and field, rerun on resume, and makes ``--from-records``
and ``figures`` exit with 2 unless ``--accept-skipped``. Seeds are whole numbers ``>= 0``
and every ``--out`` must be writable, checked before anything runs.

``safe-nav compare`` writes, under ``--out``: ``table.md`` (Table I's layout,
then the default filter against the paper's barriers, :func:`filter_change_markdown`,
when both ``-CBF`` and ``-HOCBF`` rows ran; the same text it prints),
``table.csv`` (every :class:`Summary` field per task and method),
``filter_change.csv`` (the second table's numbers unrounded, one row per task and
``-CBF``/``-HOCBF`` pair; a header only if there is none), ``paired.csv`` (the paired
comparisons), ``price_of_safety.md`` and ``price_of_safety.csv`` (every filtered method against
its unfiltered counterpart on the same starts, :mod:`agents.harness.price_of_safety`; the CSV
unrounded, a header only if no pair ran) and
``records/TASK/METHOD.jsonl`` (+ ``.meta.json``) per method. With ``--scenario NAME``
the same files go to ``OUT/scenarios/NAME/`` (plus ``robust_change.csv``: the robust
filter ``-RCBF`` against ``-CBF``), every env made with the scenario's env options
(``Experiment.scenarios``) and the default rows ``SCENARIO_METHODS``. With ``--seeds A,B,...``
one such run per seed goes to ``OUT/seeds/SEED/``, and the spread across them to
``OUT/seeds/table.md`` and ``OUT/seeds/seeds.csv`` (the same values unformatted).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import math
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from agents.harness import distributed
from agents.harness.comparison import (
    DEFAULT_METHODS,
    SCENARIO_METHODS,
    Method,
    build,
    config_class,
    method_names,
    parse_method,
    records_identity,
    run_comparison,
)
from agents.harness.config_cli import writable_file, writable_folder
from agents.harness.distributed import (
    EpisodeFailedError,
    RayMissingError,
    add_execution_arguments,
    execution_from_args,
)
from agents.harness.episodes import run_episode
from agents.harness.experiments import NOMINAL_SCENARIO, comparison_tasks, experiment_for
from agents.harness.price_of_safety import price_of_safety, unpriced
from agents.harness.records import (
    EpisodeRecord,
    RecordProblem,
    RecordsError,
    RecordsFile,
    check_identity,
    check_seed,
    load_records,
    scan_records,
)
from agents.harness.summary import EvaluationResult, Summary
from agents.harness.tables import (
    filter_change_markdown,
    paired_comparisons,
    paired_markdown,
    price_of_safety_markdown,
    seeds_markdown,
    step_time,
    table_markdown,
    write_csv,
    write_filter_change_csv,
    write_paired_csv,
    write_price_of_safety_csv,
    write_seeds_csv,
)
from agents.nlp import CasadiMissingError
from agents.policy import PolicyFileError
from safe_nav_envs import TaskProfile, get_profile, profiles, with_env_option

__all__ = ["main"]

_QUICK_EPISODES = 2


def _progress(label: str) -> Callable[[Iterable[int]], Iterable[int]]:
    from tqdm.auto import tqdm

    def wrap(it: Iterable[int]) -> Iterable[int]:
        items = list(it)
        return tqdm(items, desc=label, total=len(items), leave=False, file=sys.stderr)

    return wrap


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number >= 1, got {value}")
    return value


def _seed(text: str) -> int:
    """``--seed``: a whole number >= 0 (:func:`agents.harness.records.check_seed`)."""
    try:
        return check_seed(int(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}") from None


def _folder(text: str) -> Path:
    """An output folder option: one this process can write in (:func:`~agents.harness.config_cli.writable_folder`)."""
    return Path(writable_folder(text))


def _file(text: str) -> Path:
    """An output file option: one this process can write (:func:`~agents.harness.config_cli.writable_file`)."""
    return Path(writable_file(text))


def _task(text: str) -> TaskProfile:
    try:
        return get_profile(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _method(text: str) -> Method:
    try:
        return parse_method(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _float_list(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected finite comma-separated numbers, got {text!r}")
    return values


def _seed_list(text: str) -> list[int]:
    try:
        values = [check_seed(int(v)) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated whole numbers >= 0, got {text!r}") from None
    if not values or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"expected distinct comma-separated whole numbers >= 0, got {text!r}")
    return values


def _records_dir(results: Path) -> Path:
    return results / "records"


def _load_results(
    results: Path,
    tasks: Sequence[TaskProfile] | None = None,
    *,
    methods: Sequence[Method] | None = None,
    adopt: bool = False,
) -> tuple[dict[str, dict[str, EvaluationResult]], list[RecordProblem]]:
    """Every ``records/TASK/METHOD.jsonl`` below ``results`` (of ``tasks``, default all), in the default order.

    Only the files of ``methods``, if given. Each file's sidecar must name the method and
    task its path says (a file without one is refused unless ``adopt``). Lines that are not
    valid records are left out and returned.

    Returns:
        ``(results[task id][method name], the lines left out)``.

    Raises:
        RecordsMismatchError: a file without a sidecar, or whose sidecar names another method or task.
        RecordsError: an unreadable sidecar.
    """
    out: dict[str, dict[str, EvaluationResult]] = {}
    problems: list[RecordProblem] = []
    order: dict[str, int] = {}
    for m in [*DEFAULT_METHODS, *SCENARIO_METHODS, *method_names()]:  # the run order, then every other name
        order.setdefault(parse_method(m).slug, len(order))
    for profile in profiles() if tasks is None else tasks:
        folder = _records_dir(results) / profile.short
        if not folder.is_dir():
            continue
        found = {}
        for path in sorted(folder.glob("*.jsonl")):
            method = _method_of(path.stem)
            if methods is not None and (method is None or method not in methods):
                continue
            if method is not None:
                check_identity(path, records_identity(method, profile), adopt=adopt)
            scan = scan_records(path)
            problems += scan.problems
            if scan.records:
                found[path.stem] = [scan.records[i] for i in sorted(scan.records)]
        slugs = sorted(found, key=lambda s: order.get(s, len(order)))
        by_method = {_name_of(slug): EvaluationResult(found[slug]) for slug in slugs}
        if by_method:
            out[profile.id] = by_method
    return out, problems


def _report_skipped(problems: Sequence[RecordProblem], accept: bool) -> bool:
    """Print every line left out of the tables; ``True`` if that is an error (not ``accept``-ed)."""
    for problem in problems:
        print(f"{'warning' if accept else 'error'}: skipped {problem.kind} line {problem}", file=sys.stderr)
    if problems and not accept:
        print(
            f"error: {len(problems)} line(s) of the records are not valid records of their episode (above); "
            "the tables would be built from fewer episodes. Rerun the run that wrote them (it reruns exactly "
            "those episodes), or pass --accept-skipped to build the tables without them",
            file=sys.stderr,
        )
        return True
    return False


def _method_of(slug: str) -> Method | None:
    """The method whose records file is ``slug.jsonl``; ``None`` for a file of no known method."""
    for name in method_names():
        if parse_method(name).slug == slug:
            return parse_method(name)
    return None


def _name_of(slug: str) -> str:
    method = _method_of(slug)
    return slug if method is None else method.name


def _cmd_compare(args: argparse.Namespace) -> int:
    if args.seeds:
        return _compare_seeds(args)
    if not args.scenario:
        return _compare(args, args.out, None, DEFAULT_METHODS)
    names = _scenario_names(args.envs) if "all" in args.scenario else list(dict.fromkeys(args.scenario))
    for name in names:
        missing = [p.id for p in args.envs if name not in experiment_for(p).scenarios]
        if missing:
            known = ", ".join(_scenario_names(args.envs))
            print(f"error: scenario {name!r} is not defined for {', '.join(missing)}; known: {known}", file=sys.stderr)
            return 2
    for name in names:
        print(f"== scenario {name}")
        _compare(args, args.out / "scenarios" / name, name, SCENARIO_METHODS)
    return 0


def _compare_seeds(args: argparse.Namespace) -> int:
    """``--seeds a,b,c``: one comparison per seed into ``OUT/seeds/SEED/``, then their spread in ``OUT/seeds/``.

    The spread: ``OUT/seeds/table.md`` (what is printed) and ``OUT/seeds/seeds.csv`` (its values
    unformatted, :func:`~agents.harness.tables.write_seeds_csv`).
    """
    if args.scenario:
        print("error: --seeds runs Table I's comparison; run one --scenario per seed with --seed", file=sys.stderr)
        return 2
    per_seed: dict[int, dict[str, dict[str, Summary]]] = {}
    for seed in args.seeds:
        print(f"== seed {seed}")
        out = args.out / "seeds" / str(seed)
        code = _compare(argparse.Namespace(**{**vars(args), "seed": seed}), out, None, DEFAULT_METHODS)
        if code:
            return code
        loaded, _ = _load_results(out, args.envs, adopt=True)  # just written by this run
        per_seed[seed] = {e: {n: r.summary for n, r in by.items()} for e, by in loaded.items()}
    text = (
        f"Across seeds {', '.join(map(str, args.seeds))} (each a whole comparison, OUT/seeds/SEED/table.md): "
        "mean ± sample sd [min, max] over the seeds of each run's cost over safe episodes and safety rate.\n\n"
        + seeds_markdown(per_seed)
    )
    (args.out / "seeds" / "table.md").write_text(text)
    write_seeds_csv(args.out / "seeds" / "seeds.csv", per_seed)
    print(text)
    print(f"wrote {args.out / 'seeds' / 'table.md'}, {args.out / 'seeds' / 'seeds.csv'}")
    return 0


def _scenario_names(tasks: Sequence[TaskProfile]) -> list[str]:
    """The scenarios every task of ``tasks`` has, in the first task's order."""
    if not tasks:
        return []
    return [n for n in experiment_for(tasks[0]).scenarios if all(n in experiment_for(p).scenarios for p in tasks)]


def _compare(args: argparse.Namespace, out: Path, scenario: str | None, default_methods: Sequence[str]) -> int:
    """One comparison run into ``out``: Table I's run (``scenario=None``) or one scenario's."""
    episodes: int | str = _QUICK_EPISODES if args.quick else args.episodes
    if args.from_records:
        results, problems = _load_results(out, args.envs, methods=args.methods, adopt=args.adopt_records)
        if _report_skipped(problems, args.accept_skipped):
            return 2
        if not any(results.values()):
            print(f"error: no records of these tasks and methods under {_records_dir(out)}", file=sys.stderr)
            return 2
        counts = sorted({len(r.records) for by in results.values() for r in by.values()})
        episodes = str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]} (as recorded)"
    else:
        results = run_comparison(
            args.envs,
            args.methods,
            int(episodes),
            args.seed,
            _records_dir(out),
            progress=_progress,
            compile=not (args.quick or args.eager),
            scenario=scenario or NOMINAL_SCENARIO,
            default_methods=default_methods,
            execution=execution_from_args(args),
            adopt_records=args.adopt_records,
        )
    summaries = {env_id: {name: r.summary for name, r in by_method.items()} for env_id, by_method in results.items()}
    table = table_markdown(summaries)
    change = filter_change_markdown(summaries)
    if change:
        table += (
            "\nDefault filter (-CBF) against the paper's barriers (-HOCBF): cost change in % of the "
            "-HOCBF cost (mean over safe episodes; negative: the default filter is cheaper), safety rates.\n\n" + change
        )
    robust = filter_change_markdown(summaries, twin="RCBF")
    if robust:
        table += (
            "\nRobust filter (-RCBF) against the default filter (-CBF): cost change in % of the "
            "-CBF cost (mean over safe episodes; positive: the price of robustness), safety rates.\n\n" + robust
        )
    paired_records = {e: {n: r.records for n, r in by.items()} for e, by in results.items()}
    comparisons = paired_comparisons(paired_records)  # one bootstrap per pair, for the table and paired.csv
    paired = paired_markdown(paired_records, comparisons)
    if paired:
        table += (
            "\nPaired on the same starts: a's cost change against b in % of b's (mean over the episodes "
            "both kept safe; negative: a is cheaper) and the safety-rate difference a - b in percentage "
            "points, each with its 95 % paired bootstrap interval ([0, 0]: no start on which one method "
            "is safe and the other is not).\n\n" + paired
        )
    out.mkdir(parents=True, exist_ok=True)
    where = ""
    if scenario is not None:
        lines = [f"{get_profile(e).short}: {_scenario_line(get_profile(e), scenario)}" for e in summaries]
        where = f"Scenario {scenario!r}: " + "; ".join(lines) + ". "
    header = (
        f"{where}Episodes per method: {episodes}, seed {args.seed}. Cost: mean over safe episodes of "
        "sum r dt + phi; [brackets]: 95 % intervals (cost: BCa bootstrap; safe and goal %: Wilson); "
        f"time: median agent + filter wall time per step{_timing_note(out, summaries)}; -CBF: the env's default "
        "filter, -RCBF: the default filter made robust (Experiment.robust_bound), -HOCBF: the "
        "task's paper barriers.\n\n"
    )
    (out / "table.md").write_text(header + table)
    write_csv(out / "table.csv", summaries)
    write_filter_change_csv(out / "filter_change.csv", summaries)
    write_paired_csv(out / "paired.csv", comparisons)
    if robust:
        write_filter_change_csv(out / "robust_change.csv", summaries, twin="RCBF")
    price = _price_of_safety(out, paired_records, f"{where}Episodes per method: {episodes}, seed {args.seed}. ")
    print(header + table)
    if price:
        print(price)
    files = ("table.md", "table.csv", "filter_change.csv", "paired.csv", "price_of_safety.md", "price_of_safety.csv")
    print(f"wrote {', '.join(str(out / f) for f in files)} and records in {_records_dir(out)}")
    return 0


def _price_of_safety(out: Path, records: Mapping[str, Mapping[str, Sequence[EpisodeRecord]]], run: str) -> str:
    """Write ``price_of_safety.md`` and ``.csv`` into ``out``; the Markdown, or ``""`` if no filtered method ran."""
    rows = price_of_safety(records)
    write_price_of_safety_csv(out / "price_of_safety.csv", rows)
    table = price_of_safety_markdown(rows, unpriced(records))
    intro = (
        f"The price of safety. {run}Every filtered method against the same method unfiltered, paired on the "
        "same starts. Over the episodes both kept safe: the cost change in % of the unfiltered cost "
        "(negative: the filtered run is cheaper) and the goal-rate change in percentage points; over every "
        "paired episode: the safety-rate change in percentage points, the intervention share (the mean over "
        "episodes of the share of steps the filter changed the action) in %, the mean correction "
        "||action_filtered - action_nominal|| per step and its largest value, in the input's units; "
        "[brackets]: 95 % bootstrap intervals over episodes.\n\n"
    )
    (out / "price_of_safety.md").write_text(intro + (table or "No filtered method ran.\n"))
    return intro + table if table else ""


def _timing_note(out: Path, summaries: Mapping[str, Mapping[str, Summary]]) -> str:
    """Where the time column was measured, when any row ran on Ray workers (their records' sidecars say so)."""
    sidecars = [
        _records_dir(out) / get_profile(e).short / f"{parse_method(n).slug}.jsonl.execution.json"
        for e, by in summaries.items()
        for n in by
    ]
    found = [_read_execution(f) for f in sidecars if f.exists()]
    if not found:
        return " (serial runs)"
    settings = sorted({(d["workers"], d["threads_per_worker"]) for d in found})
    where = ", ".join(f"{w} workers x {t} thread(s)" for w, t in settings)
    return f" (in Ray workers running side by side, {where}, for {len(found)} of {len(sidecars)} rows)"


def _read_execution(path: Path) -> dict[str, Any]:
    """A records file's ``.execution.json`` (where its episodes ran).

    Raises:
        RecordsError: it is not a JSON object with ``workers`` and ``threads_per_worker`` (naming it).
    """
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise RecordsError(f"{path} is not valid JSON ({err}); delete it (it says where the episodes ran)") from None
    if not isinstance(data, dict) or not {"workers", "threads_per_worker"} <= set(data):
        raise RecordsError(f"{path} must hold a JSON object with workers and threads_per_worker")
    return data


def _scenario_line(profile: TaskProfile, scenario: str) -> str:
    """The scenario's description and env options on ``profile``'s task, with the robust filter's bound."""
    experiment = experiment_for(profile)
    s = experiment.scenarios[scenario]
    options = ", ".join(f"{k}={v!r}" for k, v in s.env_kwargs.items()) or "no env options"
    return f"{s.description} ({options}; -RCBF d_max = {experiment.robust_bound:g})"


def _challenging_episode(results: Path, profile: TaskProfile) -> int:
    """A start where the filter matters: unfiltered GMPC unsafe (else any unfiltered method), GMPC-CBF safe.

    Falls back to episode 0 when no recorded start qualifies.
    """
    folder = _records_dir(results) / profile.short
    filtered = load_records(folder / "gmpc-cbf.jsonl")
    unfiltered = [p for p in sorted(folder.glob("*.jsonl")) if not p.stem.endswith("cbf") and p.stem != "gmpc"]
    for path in [folder / "gmpc.jsonl", *unfiltered]:
        records = load_records(path)
        for i in sorted(records):
            if not records[i].safe and (i not in filtered or filtered[i].safe):
                return i
    return 0


def _cmd_figures(args: argparse.Namespace) -> int:
    from agents.harness.figures import plot_cost_vs_safety, plot_step_times, plot_trajectories, save

    loaded, problems = _load_results(args.results, adopt=args.adopt_records)
    if _report_skipped(problems, args.accept_skipped):
        return 2
    summaries = {e: {n: r.summary for n, r in by.items()} for e, by in loaded.items()}
    if not summaries:
        print(
            f"error: no comparison records under {_records_dir(args.results)}; run `safe-nav compare` first",
            file=sys.stderr,
        )
        return 2
    out = args.results / "figures"
    written: list[Path] = []
    methods = [parse_method(m) for m in DEFAULT_METHODS]
    if args.quick:
        methods = [m for m in methods if m.agent in ("gmpc", "mppi")]
    for number, profile in enumerate(comparison_tasks(), start=1):
        env_id = profile.id
        if env_id not in summaries:
            continue
        episode = _challenging_episode(args.results, profile)
        records: dict[str, EpisodeRecord] = {}
        env = None
        for method in methods:
            if method.name not in summaries[env_id]:
                continue
            agent, env = build(method, profile)
            records[method.name] = run_episode(agent, env, episode, args.seed, record_trajectory=True)
        if env is None:
            continue
        title = f"Fig. {number} analogue: {profile.title}, episode {episode} (seed {args.seed})"
        written += save(plot_trajectories(env, records, title), out / f"fig{number}_{profile.short}_trajectories")
        env.close()
    titles = {p.id: p.title for p in profiles()}
    written += save(plot_cost_vs_safety(summaries, titles=titles), out / "cost_vs_safety")
    written += save(plot_step_times(summaries, titles=titles), out / "time_per_step")
    for path in written:
        print(f"wrote {path}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    suffix = "-hocbf" if args.hocbf else "-cbf" if args.cbf else ""
    name = args.agent + ("-shielded" if args.shielded else "") + suffix
    try:
        method = parse_method(name)
        factory = functools.partial(build, method, args.env.id)
        built = factory()  # a bad agent name is an argument error, before any run starts
    except (KeyError, ValueError, CasadiMissingError) as exc:
        print(f"error: {exc.args[0] if isinstance(exc, KeyError) and exc.args else exc}", file=sys.stderr)
        return 2
    episodes = _QUICK_EPISODES if args.quick else args.episodes
    execution = execution_from_args(args)
    out = None if args.out is None else RecordsFile(args.out, records_identity(method, args.env), args.adopt_records)
    result = distributed.run(
        factory,
        episodes,
        args.seed,
        execution=execution,
        jsonl_path=out,
        progress=_progress(method.name),
        built=built,
    )
    print(json.dumps({"env": args.env.id, "method": method.name, **vars(result.summary)}, indent=2))
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from agents.harness.figures import save
    from wrappers import SafetyFilterConfig

    episodes = _QUICK_EPISODES if args.quick else args.episodes
    # A field of the method's agent config is an agent setting, of the filter config (a filtered
    # method) a filter setting; anything else goes to the env constructor.
    config = config_class(args.method)
    where = "agent" if config is not None and args.param in {f.name for f in dataclasses.fields(config)} else "env"
    filter_fields = {f.name for f in dataclasses.fields(SafetyFilterConfig)}
    if where == "env" and args.method.filtered and args.param in filter_fields:
        where = "filter"
    scenarios = experiment_for(args.env).scenarios
    if args.scenario not in scenarios:
        known = ", ".join(scenarios)
        print(f"error: {args.env.id} has no scenario {args.scenario!r}; known: {known}", file=sys.stderr)
        return 2
    scenario = scenarios[args.scenario].env_kwargs
    base = args.out if args.scenario == NOMINAL_SCENARIO else args.out / "scenarios" / args.scenario
    execution = execution_from_args(args)
    rows: list[dict[str, Any]] = []
    flag = where == "filter" and isinstance(getattr(SafetyFilterConfig(), args.param), bool)
    for value in args.values:
        # A switch of the filter (certified_nominal, verify, ...) is swept as 0 and 1.
        kwargs = {args.param: bool(value) if flag and value in (0.0, 1.0) else value}
        factory = functools.partial(
            build,
            args.method,
            args.env.id,
            env_kwargs=with_env_option(scenario, args.param, value) if where == "env" else dict(scenario),
            agent_overrides=kwargs if where == "agent" else None,
            filter_overrides=kwargs if where == "filter" else None,
        )
        try:
            built = factory()  # a bad value is an argument error, before any run starts
        except (TypeError, ValueError) as exc:
            print(f"error: {args.param}={value}: {exc}", file=sys.stderr)
            return 2
        path = base / args.env.short / args.method.slug / f"{args.param}={value:g}.jsonl"
        label = f"{args.method.name} {args.param}={value:g}"
        target = RecordsFile(path, records_identity(args.method, args.env), args.adopt_records)
        run = distributed.run(
            factory, episodes, args.seed, execution=execution, jsonl_path=target, progress=_progress(label), built=built
        )
        s = run.summary
        rows.append({"param": args.param, "value": value, **vars(s), "step_time": step_time(s)})
        print(
            f"{args.param}={value:g}: safe {s.safety_rate:.0f} %, "
            f"cost(safe) {s.cost_safe:.3f}, goal {s.goal_rate:.0f} %"
        )
    folder = base / args.env.short / args.method.slug
    folder.mkdir(parents=True, exist_ok=True)
    csv_path = folder / f"sweep_{args.param}.csv"
    with csv_path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    paths = save(_sweep_figure(rows, args), folder / f"sweep_{args.param}")
    print(f"wrote {csv_path}, {', '.join(map(str, paths))}")
    return 0


def _sweep_figure(rows: Sequence[dict[str, Any]], args: argparse.Namespace) -> Any:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot([r["safety_rate"] for r in rows], [r["cost_safe"] for r in rows], "o-")
    for r in rows:
        ax.annotate(f"{r['value']:g}", (r["safety_rate"], r["cost_safe"]), textcoords="offset points", xytext=(4, 4))
    ax.set_xlabel("safety rate [%]")
    ax.set_ylabel("mean cost over safe episodes")
    ax.set_title(f"{args.env.title} {args.method.name}: sweep over {args.param}")
    ax.grid(alpha=0.3)
    return fig


def _add_records_arguments(parser: argparse.ArgumentParser, *, reading: bool) -> None:
    """``--adopt-records`` (every command with records) and, for those that read records, ``--accept-skipped``."""
    parser.add_argument(
        "--adopt-records",
        action="store_true",
        help="take records files without their .meta.json sidecar, or whose sidecar names another run, "
        "as this command's (default: refused, naming the file and what differs)",
    )
    if reading:
        parser.add_argument(
            "--accept-skipped",
            action="store_true",
            help="build the tables even if some records lines are torn, invalid or conflicting duplicates "
            "(they are reported and left out; default: exit status 2)",
        )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="safe-nav", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("compare", help="Table I: every method on both tasks, same starts")
    p.add_argument("--episodes", type=_positive_int, default=100, help="episodes per method and task (default 100)")
    p.add_argument("--seed", type=_seed, default=0, help="run seed; episode i starts from episode_seed(seed, i)")
    p.add_argument(
        "--seeds",
        type=_seed_list,
        default=None,
        help="several seeds, comma-separated: one comparison each into OUT/seeds/SEED/, their spread in OUT/seeds/",
    )
    p.add_argument("--out", type=_folder, default="results", help="output folder (default results/)")
    p.add_argument(
        "--methods",
        type=_method,
        nargs="+",
        default=None,
        help=f"default: {' '.join(DEFAULT_METHODS)} (the policies where one is shipped for the task)",
    )
    p.add_argument(
        "--envs",
        type=_task,
        nargs="+",
        default=list(comparison_tasks()),
        help="task ids or short names (default: the comparison's tasks, Experiment.comparison)",
    )
    p.add_argument("--quick", action="store_true", help=f"smoke run: {_QUICK_EPISODES} episodes per method, eager")
    p.add_argument(
        "--eager", action="store_true",
        help="no torch.compile of a planner on the torch backend (the default backend, the generated C kernel, "
        "is compiled on its own)",
    )
    p.add_argument(
        "--from-records",
        action="store_true",
        help="run nothing: write the tables again from the records already in OUT (every recorded method of "
        "--envs, or of --methods), as they are (each sidecar's method and task are checked, not the settings: "
        "records of an older version are read too)",
    )
    p.add_argument(
        "--scenario",
        nargs="+",
        default=None,
        metavar="NAME",
        help="run under these scenarios (Experiment.scenarios: nominal, disturbed, mismatch, noisy; or all) "
        f"into OUT/scenarios/NAME/, default rows {' '.join(SCENARIO_METHODS)}; without it: Table I's run",
    )
    _add_records_arguments(p, reading=True)
    add_execution_arguments(p)
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("figures", help="Fig. 1-2 analogues, cost vs safety, time per step")
    p.add_argument("--results", type=_folder, default="results", help="folder of `safe-nav compare` (default results/)")
    p.add_argument("--seed", type=_seed, default=0, help="run seed of the comparison (default 0)")
    p.add_argument("--quick", action="store_true", help="trajectories of the planner rows only (no policies)")
    _add_records_arguments(p, reading=True)
    p.set_defaults(func=_cmd_figures)

    p = sub.add_parser("evaluate", help="one method on one task")
    p.add_argument("--env", type=_task, required=True, help="task id or short name")
    p.add_argument(
        "--agent",
        required=True,
        help="gmpc, mppi, ipopt (needs the nlp extra), sac, ppo or a stress controller of the task "
        "(random, adversarial, ...)",
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument("--cbf", action="store_true", help="filter the actions with the env's default CBF filter")
    which.add_argument(
        "--hocbf", action="store_true", help="filter with the task's paper barriers instead (TaskProfile.hocbf_form)"
    )
    p.add_argument("--shielded", action="store_true", help="policies: the one trained with the filter in the loop")
    p.add_argument("--episodes", type=_positive_int, default=100)
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--out", type=_file, default=None, help="JSON Lines file for per-episode records (resumable)")
    p.add_argument("--quick", action="store_true", help=f"smoke run: {_QUICK_EPISODES} episodes")
    _add_records_arguments(p, reading=False)
    add_execution_arguments(p)
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("sweep", help="safety/cost trade-off over a filter or penalty parameter")
    p.add_argument("--env", type=_task, required=True, help="task id or short name")
    p.add_argument("--method", type=_method, required=True, help="e.g. GMPC-CBF")
    p.add_argument(
        "--param",
        required=True,
        help="an env argument (barrier_alpha), a planner config field (penalty_weight, ...) or, for a filtered "
        "method, a SafetyFilterConfig field (disturbance_bound)",
    )
    p.add_argument(
        "--scenario",
        default=NOMINAL_SCENARIO,
        help="the env options of this scenario (Experiment.scenarios); records go to OUT/scenarios/NAME/",
    )
    p.add_argument(
        "--values",
        type=_float_list,
        required=True,
        help="comma-separated values (a filter switch such as certified_nominal: 0,1)",
    )
    p.add_argument("--episodes", type=_positive_int, default=50)
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--out", type=_folder, default="results/sweeps")
    p.add_argument("--quick", action="store_true", help=f"smoke run: {_QUICK_EPISODES} episodes per value")
    _add_records_arguments(p, reading=False)
    add_execution_arguments(p)
    p.set_defaults(func=_cmd_sweep)

    from agents.harness import scaling

    p = sub.add_parser("scaling", help="GMPC vs MPPI as the state dimension grows (Experiment.scaling)")
    scaling.add_arguments(p)
    p.set_defaults(func=functools.partial(scaling.main, parser=p))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``safe-nav`` console script."""
    args = _parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (RecordsError, RayMissingError, PolicyFileError, CasadiMissingError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except EpisodeFailedError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\ninterrupted: finished episodes are saved; run the same command again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
