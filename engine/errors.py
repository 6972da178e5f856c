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
