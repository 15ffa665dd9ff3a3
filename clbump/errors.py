"""The one error type for bad input: it names the file and what is wrong with it."""


class InputError(ValueError):
    """Bad input from the user: a file that is missing, malformed or out of range.

    The CLI prints ``str(error)`` as one line on stderr and exits with code 2.

    Parameters
    ----------
    path : str
        The file at fault (a scene, mesh or image path).
    problem : str
        What is wrong, phrased for the user.
    """

    def __init__(self, path: str, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
