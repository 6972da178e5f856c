"""``fibredem`` command line: demo, schema, validate, run."""
import argparse
import json
import sys


def _load_spec(path):
    """The validated spec, or None after printing every bad field to stderr."""
    from pydantic import ValidationError

    from .spec import Spec

    with open(path) as f:
        text = f.read()
    try:
        return Spec.model_validate_json(text)
    except ValidationError as err:
        lines = [f"{path}: invalid"]
        for e in err.errors():
            where = ".".join(str(p) for p in e["loc"])
            lines.append(f"{where}: {e['msg']} (got {e.get('input')!r})")
        print("\n".join(lines), file=sys.stderr)
        return None


def _demo(args):
    from .demo import run_demo

    print("fibredem demo: 40 fibres x 20 spheres settle onto a wall (periodic in x, y)")
    result = run_demo(steps=args.steps)
    print(json.dumps(result, indent=2))
    return 0


def _schema(args):
    from .spec import Spec

    print(json.dumps(Spec.model_json_schema(), indent=2))
    return 0


def _validate(args):
    spec = _load_spec(args.spec)
    if spec is None:
        return 2
    print(f"{args.spec}: valid ({sum(len(f.centres) for f in spec.network.fibres)} spheres, "
          f"{len(spec.protocol)} stages)")
    return 0


def _run(args):
    from .errors import StabilityError, TimeStepError
    from .runner import run_spec, write_json_atomically

    spec = _load_spec(args.spec)
    if spec is None:
        return 2
    interrupted = {"flag": False}

    def progress(stage, fraction):
        print(f"\rstage {stage + 1}/{len(spec.protocol)}: {100 * fraction:5.1f} %", end="", file=sys.stderr)
        return interrupted["flag"]

    import signal

    def on_sigint(signum, frame):
        interrupted["flag"] = True

    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        sim, summary = run_spec(spec, progress=progress)
    except TimeStepError as err:
        print(f"\nnumerics.dt: {err}", file=sys.stderr)
        return 2
    except StabilityError as err:
        print(f"\n{err}", file=sys.stderr)
        return 3
    finally:
        signal.signal(signal.SIGINT, previous)
    print(file=sys.stderr)
    summary["spec"] = spec.model_dump(mode="json")
    if args.output:
        write_json_atomically(args.output, summary)
    short = {k: v for k, v in summary.items() if k not in ("positions_m", "spec")}
    print(json.dumps(short, indent=2))
    return 0 if summary["completed"] else 130


def main(argv=None):
    parser = argparse.ArgumentParser(prog="fibredem", description="DEM of fibre networks")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run a small deposition and print its metrics")
    demo.add_argument("--steps", type=int, default=40000)
    demo.set_defaults(func=_demo)
    schema = sub.add_parser("schema", help="print the JSON Schema of a run spec")
    schema.set_defaults(func=_schema)
    validate = sub.add_parser("validate", help="check a spec and name every bad field")
    validate.add_argument("spec")
    validate.set_defaults(func=_validate)
    run = sub.add_parser("run", help="run a spec; -o writes the result (JSON) atomically")
    run.add_argument("spec")
    run.add_argument("-o", "--output")
    run.set_defaults(func=_run)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
