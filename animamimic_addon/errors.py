"""Error types with one-line, user-facing messages."""


class InputError(Exception):
    """Bad user input: a one-line message naming the input and the problem (batch exit code 2)."""

    def __init__(self, what: str, problem: str):
        self.what, self.problem = str(what), str(problem)
        super().__init__(f"{self.what}: {self.problem}")


class Cancelled(Exception):
    """The user cancelled a running job."""


class MissingWeights(InputError):
    """A learned plug-in was asked for but its local weights are absent (never downloaded)."""
