"""``fibredem`` command line."""
import argparse
import json
import sys


def _demo(args):
    from .demo import run_demo

    print("fibredem demo: 40 fibres x 20 spheres settle onto a wall (periodic in x, y)")
    result = run_demo(steps=args.steps)
    print(json.dumps(result, indent=2))
    return 0


def main(argv=None):
    parser = argparse.ArgumentParser(prog="fibredem", description="DEM of fibre networks")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run a small deposition and print its metrics")
    demo.add_argument("--steps", type=int, default=40000)
    demo.set_defaults(func=_demo)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
