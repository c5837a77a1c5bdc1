"""TemporalFlowConfig's errors reach LeRobot's CLI users as one line, the last they see.

draccus builds a config inside ``decode_dataclass``, which replaces any ValueError of its ``__post_init__`` with
``ParsingError("Couldn't instantiate class TemporalFlowConfig using the given arguments.")`` (the message only in
``__cause__``). ``lerobot-train`` prints just that (LeRobot's ``parser.wrap`` prints a DecodingError's text and exits
1); ``lerobot-eval`` parses the policy inside ``EvalPipelineConfig.__post_init__`` (``PreTrainedConfig.from_pretrained``,
a nested ``draccus.parse``), where the ParsingError escapes as two chained tracebacks.

Every one of those paths parses through ``draccus.parse`` (``parser.wrap``, ``PreTrainedConfig.from_pretrained``,
``TrainPipelineConfig.from_pretrained``). The wrapper re-raises a failure whose cause chain holds a
``TemporalFlowConfigError`` as a DecodingError whose text is that message, so LeRobot's own ``parser.wrap`` prints
``error: <message>`` and exits 1, nested or not. Any other failure passes through untouched. Installed once, when
the plugin is imported (``plugin.register``), before LeRobot's CLIs parse their arguments.
"""

from __future__ import annotations

import functools

from draccus.utils import DecodingError


class ConfigDecodingError(DecodingError):
    """A TemporalFlowConfig check, as draccus callers catch config errors; ``__cause__`` is the check's error."""


def config_error_in(exc: BaseException):
    """The TemporalFlowConfigError behind ``exc`` (itself, its causes or contexts), or None."""
    from .configuration_temporalflow import TemporalFlowConfigError

    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, TemporalFlowConfigError):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def install() -> None:
    from . import lerobot_glue

    lerobot_glue.substitute("draccus", "parse", _one_line_config_errors)


def _one_line_config_errors(original):
    @functools.wraps(original)
    def parse(*args, **kwargs):
        try:
            return original(*args, **kwargs)
        except ConfigDecodingError:
            raise  # a nested parse (lerobot-eval's policy) already made it one line
        except Exception as e:
            error = config_error_in(e)
            if error is None:
                raise
            raise ConfigDecodingError((), str(error)) from error

    return parse
