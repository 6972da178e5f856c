"""Result files: one HDF5 file per run, H5MD 1.1 where it fits, plus an XDMF sidecar for ParaView.

Layout (documented for users in docs/results.md)::

    /h5md                      version [1, 1]; author, creator (fibredem, engine version)
    /particles/fibres          box (dimension, boundary, edges), position {step, time, value [T, n, 3]},
                               radius [n], species (fibre id) [n], index_in_fibre [n]
    /connectivity/fibres_bonds [nb, 2] sphere indices; attribute particles_group = "fibres"
    /observables/<name>        {step, time, value} per recorded row (one per increment)
    /curves                    the same rows as a table: one column dataset per field, attribute columns
    /stages                    one JSON attribute per stage (kind, rows, steps, outcome)
    /parameters                spec (JSON, after defaults), seed, engine_version, git_commit, machine
    /summary                   summary metrics as attributes (and all of them as JSON)
    /state                     every array of the final state (float64): a restart point and the
                               input of a ``network: {kind: result}`` run

Writes go to a temporary file beside the target, which is renamed when complete: a crash never leaves a
half-written file under the final name.
"""
import io
import json
import math
import os
import platform
import re
import subprocess
import tempfile

import h5py
import numpy as np

from . import __version__
from .errors import CheckpointError, OutputWriteError, ResultFileError

STATE_GROUP = "state"


def git_commit():
    """The commit of the source tree this engine runs from, or 'unknown' outside a git checkout."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        out = subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5)
        if out.returncode == 0:
            dirty = subprocess.run(["git", "-C", here, "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=5).stdout.strip()
            return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return "unknown"


def machine():
    import numba
    return {"node": platform.node(), "platform": platform.platform(), "python": platform.python_version(),
            "cpus": os.cpu_count(), "numba": numba.__version__, "numba_threads": numba.get_num_threads()}


def _temporary_beside(path, suffix):
    directory = os.path.dirname(os.path.abspath(path)) or "."
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=directory)
    os.close(fd)
    return tmp


def _umask():
    """The process umask, read without changing it where Linux reports it (os.umask can only be read
    by setting it, which would race with another thread creating a file)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path, write, suffix=""):
    """Call ``write(temporary_path)``, then rename onto ``path``; the temporary goes on failure.

    The finished file gets the mode a plain ``open(path, "w")`` would give it (0666 less the umask):
    mkstemp's 0600 is right while the file is incomplete, but would keep a result from the other
    users and services (a web server, a shared volume) that read it."""
    try:
        tmp = _temporary_beside(path, suffix)
    except OSError as err:
        raise _refused(path, err) from err
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        refused = _refused(path, err)
        if refused is None:
            raise
        raise refused from err


def _write_hdf5(tmp, fill):
    """The HDF5 file that ``fill(file)`` makes, written to ``tmp``: built in memory, then written with
    one plain write. HDF5 writing to disk that fails to write as it closes the file (a full disk, a
    file-size limit) leaves a file ID that cannot be closed, and the process crashed: a segfault
    after the run's 4 minutes, with the temporary left beside the result (2026-12-25; h5py issues
    914 and 2160, where HDF5's maintainers advise making the file elsewhere and copying it). In
    memory HDF5 cannot fail to write, and the one write to disk fails as a plain OSError. The cost
    is the file's size in memory while it is written (once: a BytesIO's buffer is written as it
    is, where HDF5's core driver copied its image out, twice the size; 166 MB file, peak RSS 315
    against 466 MB, the same 3.5-4.4 s either way, 2026-12-25)."""
    image = io.BytesIO()
    with h5py.File(image, "w") as f:
        fill(f)
    with open(tmp, "wb") as out:
        out.write(image.getbuffer())


#: HDF5's words for a failed write() under h5py's RuntimeError (raised where a close flushes:
#: "file write failed: ..., errno = 28, error message = 'No space left on device', ...").
_HDF5_WRITE_FAILED = re.compile(r"file write failed:.*?errno = (\d+)", re.S)


def _refused(path, err):
    """An ``OutputWriteError`` for a write the file system refused, or None for any other error (a
    bug, an interrupt), which goes on as it is. h5py raises a refused write as OSError where a
    dataset is written and as RuntimeError where closing the file flushes it (seen with a full disk,
    2026-12-25); both carry the system's errno."""
    errno = err.errno if isinstance(err, OSError) else None
    if errno is None and isinstance(err, RuntimeError):
        found = _HDF5_WRITE_FAILED.search(str(err))
        errno = int(found.group(1)) if found else None
    if not errno:
        return None
    return OutputWriteError(path, errno, os.strerror(errno))


def _json_attr(value):
    """JSON text of ``value``; a non-finite number becomes null (JSON has no NaN, and a results file
    never holds one from the dynamics)."""
    return json.dumps(_finite_json(value), default=_jsonable, allow_nan=False)


def _finite_json(x):
    if isinstance(x, dict):
        return {k: _finite_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return _finite_json(x.tolist())
    if isinstance(x, (float, np.floating)) and not math.isfinite(x):
        return None
    return x


def _jsonable(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x)}")


def write_result(path, *, spec, scene, sim, recorder, stages, summary, extra_parameters=None):
    """Write the run's HDF5 file atomically and its XDMF sidecar; returns the XDMF path."""
    def fill(f):
        h5md = f.create_group("h5md")
        h5md.attrs["version"] = np.array([1, 1], dtype=np.int32)
        f.create_group("h5md/author").attrs["name"] = "fibredem"
        creator = f.create_group("h5md/creator")
        creator.attrs["name"] = "fibredem"
        creator.attrs["version"] = __version__

        part = f.create_group("particles/fibres")
        box = part.create_group("box")
        box.attrs["dimension"] = np.int32(3)
        box.attrs["boundary"] = np.array([b"periodic" if p else b"none" for p in sim.periodic])
        box.create_dataset("edges", data=np.asarray(sim.box_length, dtype=np.float64)).attrs["unit"] = "m"
        pos = part.create_group("position")
        snaps = recorder.snapshots
        n = scene.n_spheres
        pos.create_dataset("step", data=np.array([s[0] for s in snaps], dtype=np.int64))
        pos.create_dataset("time", data=np.array([s[1] for s in snaps], dtype=np.float64)).attrs["unit"] = "s"
        value = np.stack([s[2] for s in snaps]) if snaps else np.zeros((0, n, 3), dtype=np.float32)
        pos.create_dataset("value", data=value, chunks=(1, max(n, 1), 3) if snaps else None,
                           compression="gzip" if snaps else None).attrs["unit"] = "m"
        part.create_dataset("radius", data=scene.radius).attrs["unit"] = "m"
        part.create_dataset("species", data=scene.fibre_id.astype(np.int64))
        part.create_dataset("index_in_fibre", data=scene.index_in_fibre.astype(np.int64))
        bonds = f.create_dataset("connectivity/fibres_bonds",
                                 data=np.asarray(scene.bond_pairs, dtype=np.int64).reshape(-1, 2))
        bonds.attrs["particles_group"] = "fibres"

        columns = recorder.columns()
        steps = columns["step"].astype(np.int64)
        times = columns["time_s"]
        obs = f.create_group("observables")
        curves = f.create_group("curves")
        for name, col in columns.items():
            if name in ("step", "time_s"):
                continue
            g = obs.create_group(name)
            g.create_dataset("step", data=steps)
            g.create_dataset("time", data=times)
            g.create_dataset("value", data=col)
        for name, col in columns.items():
            curves.create_dataset(name, data=col)
        curves.attrs["columns"] = _json_attr(list(columns))

        st = f.create_group("stages")
        st.attrs["count"] = len(stages)
        for s in stages:
            st.attrs[f"{s['index']:03d}"] = _json_attr(s)

        par = f.create_group("parameters")
        par.attrs["spec"] = spec.model_dump_json()
        par.attrs["seed"] = spec.seed
        par.attrs["engine_version"] = __version__
        par.attrs["git_commit"] = git_commit()
        par.attrs["machine"] = _json_attr(machine())
        par.attrs["dt_s"] = sim.dt
        par.attrs["critical_dt_s"] = sim.critical_dt
        par.attrs["critical_dt_limited_by"] = sim.critical_dt_limit
        for k, v in (extra_parameters or {}).items():
            par.attrs[k] = _json_attr(v) if isinstance(v, (dict, list)) else v

        summ = f.create_group("summary")
        summ.attrs["json"] = _json_attr(summary)
        for k, v in _flatten(summary).items():
            if isinstance(v, (float, np.floating)) and not math.isfinite(v):
                continue
            if isinstance(v, (bool, int, float, str, np.floating, np.integer)):
                summ.attrs[k] = v

        state = sim.state()
        group = f.create_group(STATE_GROUP)
        broken = sorted(k for k, v in state.items() if v.dtype.kind == "f" and not np.isfinite(v).all())
        if broken:
            # A blown-up state is of no use to resume from and must not pass for data.
            group.attrs["omitted"] = ("the state was not finite when the run stopped "
                                      f"({', '.join(broken)}); see summary.reason")
        else:
            write_state(group, state)
    atomic_write(path, lambda tmp: _write_hdf5(tmp, fill), suffix=".h5")
    xdmf = os.path.splitext(path)[0] + ".xdmf"
    atomic_write(xdmf, lambda tmp: _write_xdmf(tmp, os.path.basename(path), scene.n_spheres,
                                               recorder.snapshots), suffix=".xdmf")
    return xdmf


def write_state(group, state):
    for k, v in state.items():
        group.create_dataset(k, data=v)


def read_state(group):
    out = {}

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            out[name] = obj[()]
    group.visititems(visit)
    return out


def _flatten(d, prefix=""):
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _write_xdmf(tmp, h5_name, n, snapshots):
    grids = []
    for t, (step, time, _) in enumerate(snapshots):
        grids.append(f"""      <Grid Name="step {step}" GridType="Uniform">
        <Time Value="{time:.9g}"/>
        <Topology TopologyType="Polyvertex" NumberOfElements="{n}"/>
        <Geometry GeometryType="XYZ">
          <DataItem ItemType="HyperSlab" Dimensions="{n} 3" Type="HyperSlab">
            <DataItem Dimensions="3 3" Format="XML">{t} 0 0  1 1 1  1 {n} 3</DataItem>
            <DataItem Dimensions="{len(snapshots)} {n} 3" NumberType="Float" Precision="4"
                      Format="HDF">{h5_name}:/particles/fibres/position/value</DataItem>
          </DataItem>
        </Geometry>
        <Attribute Name="fibre" AttributeType="Scalar" Center="Node">
          <DataItem Dimensions="{n}" NumberType="Int" Precision="8" Format="HDF">{h5_name}:/particles/fibres/species</DataItem>
        </Attribute>
        <Attribute Name="radius" AttributeType="Scalar" Center="Node">
          <DataItem Dimensions="{n}" NumberType="Float" Precision="8" Format="HDF">{h5_name}:/particles/fibres/radius</DataItem>
        </Attribute>
      </Grid>""")
    text = ("""<?xml version="1.0" ?>
<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>
<Xdmf Version="3.0">
  <Domain>
    <Grid Name="fibres" GridType="Collection" CollectionType="Temporal">
""" + "\n".join(grids) + """
    </Grid>
  </Domain>
</Xdmf>
""")
    with open(tmp, "w") as f:
        f.write(text)


def open_result(path):
    """``path`` opened for reading as a fibredem result file, or ``ResultFileError`` saying what it is
    instead: missing, not HDF5, a checkpoint, or another program's HDF5 (h5py's own errors name the
    HDF5 library's call, not the user's mistake)."""
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        raise ResultFileError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ResultFileError(f"{path}: a folder, not a result file") from None
    except OSError as err:
        raise ResultFileError(f"{path}: not an HDF5 file ({err})") from None
    if "summary" not in f or "parameters" not in f:
        checkpoint = "stage_index" in f.attrs
        f.close()
        if checkpoint:
            raise ResultFileError(f"{path}: a checkpoint, not a result file (run its spec again with "
                                  f"--checkpoint {path} to resume it)")
        raise ResultFileError(f"{path}: an HDF5 file but not a fibredem result (no /summary and /parameters)")
    return f


def read_summary(path):
    """(summary dict, parameters dict, curves dict of arrays) of a result file."""
    with open_result(path) as f:
        summary = json.loads(f["summary"].attrs["json"])
        par = f["parameters"]
        parameters = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in par.attrs.items()}
        parameters = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in parameters.items()}
        curves = {k: f["curves"][k][()] for k in json.loads(f["curves"].attrs["columns"])}
    return summary, parameters, curves


def read_final_state(path):
    """(state arrays, scene arrays) of a result: what a ``network: {kind: result}`` run starts from."""
    with open_result(path) as f:
        if STATE_GROUP not in f:
            raise ValueError(f"{path}: no /{STATE_GROUP} group (not a complete fibredem result)")
        if "omitted" in f[STATE_GROUP].attrs:
            raise ValueError(f"{path}: no final state to start from: {f[STATE_GROUP].attrs['omitted']}")
        state = read_state(f[STATE_GROUP])
        part = f["particles/fibres"]
        scene = {"radius": part["radius"][()], "fibre_id": part["species"][()],
                 "index_in_fibre": part["index_in_fibre"][()],
                 "bond_pairs": f["connectivity/fibres_bonds"][()],
                 "box_length": part["box/edges"][()],
                 "periodic": [b == b"periodic" for b in part["box"].attrs["boundary"]]}
    return state, scene


def read_stages(path):
    """The stage records of a result file, in order."""
    with open_result(path) as f:
        st = f["stages"].attrs
        return [json.loads(st[f"{i:03d}"]) for i in range(int(st["count"]))]


def save_checkpoint(path, spec, runner):
    """Everything a run needs to continue, written atomically: after a completed stage, or inside a
    compress/unload stage after an increment or a deposit after a check (``runner.stage_state`` holds
    that stage's loop state)."""
    def fill(f):
        f.attrs["spec"] = spec.model_dump_json()
        f.attrs["stage_index"] = runner.stage_index
        f.attrs["stage_results"] = _json_attr(runner.stage_results)
        f.attrs["stage_state"] = _json_attr(runner.stage_state)
        f.attrs["first_step"] = runner.first_step
        f.attrs["wall_clock_s"] = runner.wall_clock_s()
        write_state(f.create_group(STATE_GROUP), runner.sim.state())
        rows = f.create_group("rows")
        for k, v in runner.recorder.columns().items():
            rows.create_dataset(k, data=v)
        snaps = f.create_group("snapshots")
        for n, (step, time, value) in enumerate(runner.recorder.snapshots):
            d = snaps.create_dataset(f"{n:06d}", data=value)
            d.attrs["step"] = step
            d.attrs["time"] = time
    atomic_write(path, lambda tmp: _write_hdf5(tmp, fill), suffix=".h5")


def check_checkpoint(path, spec):
    """Raise ``CheckpointError`` unless ``path`` is a checkpoint this spec can resume from."""
    try:
        with h5py.File(path, "r") as f:
            written_by = f.attrs.get("spec")
    except OSError as err:
        raise CheckpointError(f"{path}: not a readable checkpoint ({err})") from None
    if written_by is None:
        raise CheckpointError(f"{path}: not a fibredem checkpoint (no spec attribute)")
    # Compared as specs, not as text: a checkpoint written by an earlier build lacks the fields added
    # since (e.g. network.rest_shape), whose defaults are what every run did before, so it is the same
    # spec and resumes; a job requeued across an upgrade must not lose its hours of steps.
    try:
        theirs = type(spec).model_validate_json(written_by).model_dump()
    except ValueError:                  # a field since removed or renamed, or not a spec at all
        theirs = None
    if theirs != spec.model_dump():     # (the values; not which fields each document happened to set)
        raise CheckpointError(f"{path}: the checkpoint belongs to a different spec (remove it to start "
                              "afresh)")


def load_checkpoint(path, spec, runner):
    """Restore a ``save_checkpoint`` file into a fresh runner of the same spec."""
    check_checkpoint(path, spec)
    with h5py.File(path, "r") as f:
        runner.sim.load_state(read_state(f[STATE_GROUP]))
        runner.stage_index = int(f.attrs["stage_index"])
        runner.stage_results = json.loads(f.attrs["stage_results"])
        runner._resume_state = json.loads(f.attrs["stage_state"]) if "stage_state" in f.attrs else None
        # (A checkpoint from before these were kept: the rate of this run's own steps and time.)
        runner.first_step = int(f.attrs.get("first_step", runner.sim.step))
        runner.earlier_wall_clock_s = float(f.attrs.get("wall_clock_s", 0.0))
        for k in runner.recorder.rows:
            runner.recorder.rows[k] = list(f["rows"][k][()])
        runner.recorder.snapshots = [(int(d.attrs["step"]), float(d.attrs["time"]), d[()])
                                     for _, d in sorted(f["snapshots"].items())]
