"""Errors the engine raises with enough context to act on."""


class StabilityError(RuntimeError):
    """A stability guard stopped the run: names the step, the sphere and the likely cause."""

    def __init__(self, step, sphere, cause, value):
        self.step = step
        self.sphere = sphere
        self.cause = cause
        self.value = value
        super().__init__(f"stability guard tripped at step {step}, sphere {sphere}: {cause}")


class TimeStepError(ValueError):
    """A requested time step is above the stable limit."""


class CheckpointError(ValueError):
    """A checkpoint file that cannot be resumed from: unreadable, or written by another spec."""


class ResultFileError(ValueError):
    """A path given as a result file that is not one: missing, not HDF5, or not a fibredem result."""


class OutputWriteError(OSError):
    """A result, sidecar, plot or checkpoint file that the file system refused (no space left, a quota,
    a file-size limit, a folder gone read-only): names the file and the system's reason. Nothing is
    left under the file's name, and no temporary beside it."""

    def __init__(self, path, errno, reason):
        super().__init__(errno, f"cannot write {path}: {reason}")
        self.path = path
        self.reason = reason

    def __str__(self):
        return self.strerror        # without OSError's "[Errno 28] " in front
