"""``robustdrive suites`` and ``robustdrive zoo``: the route suites and the model zoo."""

from __future__ import annotations

import argparse
from pathlib import Path

from robustdrive.cli.common import EXIT_OK, UsageError, suite_named, writable_file, write_file
from robustdrive.config import HOME_ENV


def cmd_suites(args: argparse.Namespace) -> int:
    from robustdrive.sim.routes import list_suites, suite_statistics

    names = [args.suite] if args.suite else list_suites()
    if args.xml:
        return _write_route_xml(names, Path(args.xml))
    for name in names:
        suite = suite_named(name)
        st = suite_statistics(suite)
        ln = st["length_m"]
        print(f"{name}: {suite.description}")
        print(f"  {st['routes']} routes in {', '.join(st['towns'])}; length {ln['min']:.0f}-{ln['max']:.0f} m "
              f"(mean {ln['mean']:.0f} m, total {ln['total'] / 1000:.1f} km)")
        print(f"  per route: {st['signalised_per_route']:.1f} signalised junctions, {st['stop_signs_per_route']:.1f} stop signs, "
              f"{st['turns_per_route']:.1f} turns, {st['scenarios_per_route']:.1f} scenarios; "
              f"traffic {st['traffic']['n_vehicles']} vehicles, {st['traffic']['n_walkers']} pedestrians")
        if args.routes:
            for r in suite.routes:
                kinds = ", ".join(sc.type for sc in r.scenarios) or "-"
                print(f"    {r.id}  ({len(r.lanes)} lanes; scenarios: {kinds})")
    return EXIT_OK


def _write_route_xml(names: list[str], out: Path) -> int:
    """``<out>/<suite>.xml``: each suite as a CARLA route file (robustdrive.sim.routes.route_xml)."""
    from robustdrive.sim.routes import route_xml

    for suite in [suite_named(name) for name in names]:
        path = out / f"{suite.name}.xml"
        try:
            out.mkdir(parents=True, exist_ok=True)
            path.write_text(route_xml(suite))
        except OSError as exc:
            raise UsageError(f"--xml {out}: cannot write {path} ({exc.strerror})") from None
        print(f"wrote {path}")
    return EXIT_OK


def _zoo_lookup(rows: list[dict]) -> str:
    """Where the zoo's checkpoints are read from, for ``robustdrive zoo`` (numbered as the table's
    ``from`` column when the rows come from more than one)."""
    from robustdrive.config import artifact_dirs
    from robustdrive.models.zoo_table import zoo_sources

    sources = zoo_sources(rows)
    if len(sources) > 1:
        dirs = ", ".join(f"{i} {d}" for i, d in enumerate(sources, 1))
    else:
        dirs = ", ".join(map(str, artifact_dirs("models"))) or "nowhere (no zoo shipped with this install)"
    return f"checkpoints from: {dirs} (first match wins; --home DIR or ${HOME_ENV}=DIR looks in DIR/models and DIR/dots first)"


def cmd_zoo(args: argparse.Namespace) -> int:
    from robustdrive.models.zoo_table import format_zoo, zoo_rows

    if args.markdown:
        writable_file(args.markdown, "--markdown")
    rows = zoo_rows()
    print(format_zoo(rows))
    print(_zoo_lookup(rows))
    if args.markdown:
        write_file(args.markdown, format_zoo(rows, markdown=True) + "\n")
        print(f"wrote {args.markdown}")
    return EXIT_OK


def add_commands(sub: argparse._SubParsersAction) -> None:
    """The listing commands."""
    s = sub.add_parser("suites", help="list the route suites and their statistics")
    s.add_argument("suite", nargs="?", help="one suite only")
    s.add_argument("--routes", action="store_true", help="also list every route")
    s.add_argument("--xml", metavar="DIR", help="write each suite as a CARLA route file DIR/<suite>.xml (route ids = "
                                                "the RouteScenario_<n> of simulation_results.json) instead of listing")
    s.set_defaults(fn=cmd_suites)

    s = sub.add_parser("zoo", help="list the models with their cards (params, training, clean DS)")
    s.add_argument("--markdown", metavar="FILE", help="also write the table as Markdown (e.g. models/README.md)")
    s.set_defaults(fn=cmd_zoo)
