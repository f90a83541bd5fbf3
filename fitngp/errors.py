"""Project-wide error kinds that the CLI maps to exit codes (0 done, 1 job failed, 2 bad input)."""


class InputError(ValueError):
    """Bad input (a file, a field, an argument). The message names it and says what to do. Exit 2."""


class JobFailed(RuntimeError):
    """The job ran but could not finish; the message says why. Exit 1."""


class QualityGateFailed(JobFailed):
    """A stage finished but its result is below a quality gate (a starved field, nothing found).
    ``gate`` names the option that set the threshold; ``hint`` says what to try. Exit 1."""

    def __init__(self, message: str, gate: str, hint: str):
        super().__init__(message)
        self.gate = gate
        self.hint = hint


class ComputeDeviceLost(JobFailed):
    """The GPU (or the device the field or the fit runs on) went away mid-stage. Exit 1; the
    stage is resumable from its last checkpoint."""

    hint = ("check the device (nvidia-smi; a reset or a reboot may be needed), then resume: the field "
            "continues from its last checkpoint, the fit starts again")
