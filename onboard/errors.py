"""The project's error root: input from outside the process (a file, a message, a config, an override) that cannot
be used. Every parser raises a subclass of :class:`InputError` whose message names the file (and line or field);
the command line reports these, and only these, as a user's error (anything else is a bug and keeps its traceback).

Areas: ``ConfigError`` (config files and overrides), ``DatasetError`` (KITTI / EuRoC folders, MCAP logs,
trajectories), ``MessageError`` (Zenoh messages), ``PlyError`` (3DGS PLY), ``KeyframeRecordError`` /
``KeyframeDatabaseError`` (keyframe archives), ``FlightFormatError`` (the flight folder), ``ModelMissingError``
(a model file set-up did not export).
"""


class InputError(ValueError):
    """Input that cannot be used; the message names where it came from."""
