"""The two exceptions every pipeline speaks: bad input the user can fix, and a cancelled job."""


class InputError(ValueError):
    """Input the user can fix; the message names the object/file and the field, and what to do."""


class Cancelled(Exception):
    """Raised by a progress callback when the user asked the job to stop."""
