"""``fibredem``: the engine's commands (run, validate, show, plot, schema) plus the service's:
serve, worker, user add, submit, and the demo (a whole job through the embedded service)."""
import argparse
import ipaddress
import json
import os
import socket
import sys
import threading
import time


def _loopback(host):
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


def _serve(args):
    import uvicorn

    from .server import build_app
    from .settings import Settings

    settings = Settings()
    if not settings.auth and not _loopback(args.host):
        print(f"refusing to serve on {args.host} without authentication: unset FIBREDEM_AUTH=0 or bind to "
              f"127.0.0.1", file=sys.stderr)
        return 2
    mode = f"Celery workers via {settings.broker_url}" if settings.broker_url else "embedded worker"
    print(f"fibredem API on http://{args.host}:{args.port} ({mode}; catalog {settings.database_url}; "
          f"results in {settings.jobs_dir})", file=sys.stderr)
    uvicorn.run(build_app(settings), host=args.host, port=args.port, log_level="warning")
    return 0


def _worker(args):
    from worker.tasks import app

    argv = ["worker", "--loglevel", "INFO", "-Q", "fibredem", "--concurrency", str(args.concurrency),
            "--pool", "prefork" if args.concurrency > 1 else "solo"]
    app.worker_main(argv)
    return 0


def _user_add(args):
    from .catalog import Catalog
    from .settings import Settings

    catalog = Catalog(Settings().database_url)      # (a bad setting is main's to report)
    try:
        token = catalog.add_user(args.name)
    except ValueError as err:            # the name taken, or not a name
        print(f"fibredem user add: {err}", file=sys.stderr)
        return 2
    print(token)
    return 0


def _whole_number(low, high, words):
    """An argparse type: a whole number from ``low`` to ``high`` (None: no upper bound), refused in
    ``words`` (uvicorn answered a port of 99999 with an OverflowError's traceback)."""
    def parse(text):
        try:
            n = int(text)
        except ValueError:
            n = None
        if n is None or n < low or (high is not None and n > high):
            raise argparse.ArgumentTypeError(f"{words} (got {text!r})")
        return n
    return parse


_port = _whole_number(1, 65535, "a TCP port is a whole number from 1 to 65535")
_count = _whole_number(1, None, "a whole number of at least 1")


def _progress_printer():
    """A bar of the job's progress whose time left is the job's own ETA (``eta_s``, the worker's pace
    of this attempt): tqdm's would be the progress over the time since submitting, the wait in the
    queue, the set-up and a first run's compiling included. Once the job names the earlier job its
    progress is read by (``progress_read_by``), a line says so, as `fibredem run`'s does."""
    from tqdm import tqdm

    from engine.cli import bar_format
    bar = tqdm(total=100.0, file=sys.stderr, bar_format=bar_format(None))
    said = set()

    def show(doc):
        read_by = doc.get("progress_read_by")
        if read_by and read_by not in said:
            said.add(read_by)
            bar.write(f"  progress: read by the steps each stage took in job {read_by}, which ran the same spec",
                      file=sys.stderr)
        bar.n = min(float(doc.get("progress") or 0.0), 100.0)
        bar.set_description_str(f"{doc['status']} {doc.get('stage') or ''} {doc.get('message') or ''}"[:60],
                                refresh=False)
        eta_s = doc.get("eta_s")
        bar.bar_format = bar_format(eta_s)
        bar.refresh()
    return bar, show


def _submit(args):
    from engine.cli import EXIT_NOT_SAVED, make_folder_of

    from .client import Client

    try:
        with open(args.spec, encoding="utf-8") as f:
            spec = json.load(f)
    except FileNotFoundError:
        print(f"{args.spec}: no such file", file=sys.stderr)
        return 2
    except (OSError, ValueError) as err:        # a folder, no permission, not UTF-8, not JSON
        print(f"{args.spec}: cannot read it as a JSON spec ({err})", file=sys.stderr)
        return 2
    # As `fibredem run` does: a wait of hours must not end in finding that -o cannot be written.
    problem = args.output and make_folder_of(args.output)
    if problem:
        print(f"-o: {problem}", file=sys.stderr)
        return 2
    client = Client(args.server, token=args.token)
    doc = client.submit(spec, tags=args.tag or [], idempotency_key=args.idempotency_key)
    print(f"job {doc['jobID']}: {doc['status']}", file=sys.stderr)
    for advice in doc.get("advisories") or []:
        print(f"advice: {advice}", file=sys.stderr)
    if not args.wait:
        print(json.dumps(doc, indent=2))
        return 0
    bar, show = _progress_printer()
    final = client.wait(doc["jobID"], progress=show)
    bar.close()
    # A job cancelled before it started has no result file; one that failed or was cancelled while
    # running keeps what it computed in one, which -o fetches as it does a successful job's.
    has_result = any(link.get("rel") == "enclosure" for link in final.get("links") or [])
    if args.output and has_result:
        try:
            client.download(doc["jobID"], args.output)
        except OSError as err:              # a full disk, a quota: the job's result stays on the server
            print(f"-o: cannot write {args.output}: {err.strerror or err}; the result stays on the server: "
                  f"{str(client.http.base_url).rstrip('/')}/jobs/{doc['jobID']}/results/result.h5", file=sys.stderr)
            return EXIT_NOT_SAVED
        print(f"result: {args.output}", file=sys.stderr)
    elif args.output:
        print(f"no result file: the job is {final['status']} ({final.get('message') or 'no message'})",
              file=sys.stderr)
    ended = final["status"] == "successful" or (final["status"] == "dismissed" and has_result)
    print(json.dumps(client.results(doc["jobID"])["summary"] if ended else final, indent=2))
    return 0 if final["status"] == "successful" else 3


def _demo(args):
    """The README's first command: start the embedded service on a free loopback port, submit the demo
    spec over HTTP, follow its progress, download the result and print the metrics and the files."""
    import uvicorn

    from engine.cli import _print_summary
    from engine.demo import DEMO_SPEC

    from .catalog import Job
    from .client import Client
    from .server import build_app
    from .settings import Settings

    directory = os.path.abspath(args.directory)
    os.environ.setdefault("FIBREDEM_AUTH", "0")
    settings = Settings(data_dir=directory, broker_url="", auth=False)
    app = build_app(settings)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    url = f"http://127.0.0.1:{port}"
    print(f"fibredem demo: embedded service at {url} (catalog and results in {directory})")
    print(f"submitting: {DEMO_SPEC['network']['fibres']['count']} fibres deposited, compressed to "
          f"{DEMO_SPEC['protocol'][1]['target_pressure']:g} Pa and unloaded")
    client = Client(url)
    doc = client.submit(DEMO_SPEC, tags=["demo"])
    bar, show = _progress_printer()
    final = client.wait(doc["jobID"], progress=show, poll_s=0.5)
    bar.close()
    if final["status"] != "successful":
        print(f"job {doc['jobID']} {final['status']}: {final['message']}", file=sys.stderr)
        server.should_exit = True
        return 3
    results = client.results(doc["jobID"])
    with app.state.catalog.session() as s:
        hdf5 = s.get(Job, doc["jobID"]).result_path
    job_dir = os.path.dirname(hdf5)
    files = {"hdf5": hdf5, "xdmf": os.path.splitext(hdf5)[0] + ".xdmf",
             "plots": [os.path.join(job_dir, os.path.basename(p)) for p in results["links"]["plots"]]}
    _print_summary(results["summary"], files)
    server.should_exit = True
    thread.join(timeout=10)
    return 0


def _job(args):
    """``fibredem job status|cancel|resume ID``: what the API's GET /jobs/{id}, DELETE /jobs/{id} and
    POST /jobs/{id}/resume do, for a user at a shell (a failed job's message names the resume)."""
    from .client import Client

    client = Client(args.server, token=args.token)
    act = {"status": client.status, "cancel": client.cancel, "resume": client.resume}[args.action]
    doc = act(args.job_id)
    print(f"job {doc['jobID']}: {doc['status']} ({doc.get('message') or 'no message'})", file=sys.stderr)
    print(json.dumps(doc, indent=2))
    return 0


def main(argv=None):
    from engine.cli import build_parser, stdout_gone

    parser, sub = build_parser()
    demo = sub.choices["demo"]
    demo.set_defaults(func=_demo)
    serve = sub.add_parser("serve", help="run the API (embedded worker unless FIBREDEM_BROKER_URL is set)")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=_port, default=8000)
    serve.set_defaults(func=_serve)
    worker = sub.add_parser("worker", help="run a Celery worker on FIBREDEM_BROKER_URL")
    worker.add_argument("--concurrency", type=_count, default=1)
    worker.set_defaults(func=_worker)
    user = sub.add_parser("user", help="manage API users")
    user_sub = user.add_subparsers(dest="user_command", required=True)
    add = user_sub.add_parser("add", help="create a user and print its API token")
    add.add_argument("name")
    add.set_defaults(func=_user_add)
    submit = sub.add_parser("submit", help="submit a spec to a server")
    submit.add_argument("spec")
    submit.add_argument("--server", default=os.environ.get("FIBREDEM_SERVER", "http://127.0.0.1:8000"))
    submit.add_argument("--token", default=None, help="API token (default: FIBREDEM_TOKEN)")
    submit.add_argument("--tag", action="append")
    submit.add_argument("--idempotency-key")
    submit.add_argument("--wait", action="store_true", help="follow progress until the job ends")
    submit.add_argument("-o", "--output", help="with --wait: download the HDF5 result here")
    submit.set_defaults(func=_submit)
    job = sub.add_parser("job", help="a submitted job: its status, cancel it, or resume a failed one "
                                     "from the checkpoint the server kept")
    job.add_argument("action", choices=("status", "cancel", "resume"))
    job.add_argument("job_id")
    job.add_argument("--server", default=os.environ.get("FIBREDEM_SERVER", "http://127.0.0.1:8000"))
    job.add_argument("--token", default=None, help="API token (default: FIBREDEM_TOKEN)")
    job.set_defaults(func=_job)
    args = parser.parse_args(argv)
    import httpx

    from .client import FibredemError
    from .settings import SettingsError
    try:
        return args.func(args)
    except SettingsError as err:
        print(f"fibredem: bad setting: {err}", file=sys.stderr)
        return 2
    except FibredemError as err:        # the server's answer, one line per bad field of a 422
        print(f"fibredem: {err}", file=sys.stderr)
        return 2
    except httpx.TransportError as err:
        print(f"fibredem: cannot reach the server at {getattr(args, 'server', '?')}: {err} (is `fibredem "
              f"serve` running there? --server or FIBREDEM_SERVER say where)", file=sys.stderr)
        return 2
    except BrokenPipeError as err:
        return stdout_gone(err)


if __name__ == "__main__":
    sys.exit(main())
