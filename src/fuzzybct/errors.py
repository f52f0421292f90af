"""The one exception type that fuzzybct raises for bad input.

Every refusal of a user's input (a scenario file, a graph, a parameter, a
command-line option) raises :class:`ScenarioError`, a subclass of
:class:`ValueError`, with a one-line message that names the source (file), the
field, the offending value and the rule it breaks.
"""

from __future__ import annotations

import os

__all__ = ["ScenarioError"]


class ScenarioError(ValueError):
    """Bad input: a scenario, graph, parameter or option that breaks a rule.

    Parameters
    ----------
    message : str
        The rule that is broken, phrased for the user.
    field : str, optional
        Dotted path of the offending field (``"graph.adjacency"``).
    value : object, optional
        The offending value, echoed in the message.
    source : str, optional
        The file (or other origin) the value came from.

    Notes
    -----
    ``str(err)`` is a single line: ``"<source>: <field> = <value>: <message>"``
    with the parts that are unknown left out.
    """

    _MISSING = object()

    def __init__(self, message: str, *, field: str | None = None,
                 value: object = _MISSING, source: str | None = None):
        self.rule = message
        self.field = field
        self.value = None if value is ScenarioError._MISSING else value
        self.has_value = value is not ScenarioError._MISSING
        self.source = source
        super().__init__(self._format())

    def _format(self) -> str:
        head = []
        if self.source:
            head.append(str(self.source))
        if self.field:
            if self.has_value:
                head.append(f"{self.field} = {_short(self.value)}")
            else:
                head.append(self.field)
        elif self.has_value:
            head.append(f"value {_short(self.value)}")
        text = ": ".join(head + [self.rule])
        return " ".join(text.split())  # always one line

    def with_source(self, source: str) -> "ScenarioError":
        """Return a copy of this error that names `source` (a file).

        Parameters
        ----------
        source : str
            The file (or other origin) to name.

        Returns
        -------
        ScenarioError
        """
        kw = {"field": self.field, "source": source}
        if self.has_value:
            kw["value"] = self.value
        return ScenarioError(self.rule, **kw)


def _short(value: object, limit: int = 80) -> str:
    """``repr(value)``, at most about `limit` characters, cut in the middle.

    The end is kept whole where it is a path's last part (a file name), so a
    message about ``/a/long/folder/existing.nc`` still names ``existing.nc``.
    """
    text = repr(value)
    if len(text) <= limit:
        return text
    tail = max(limit // 3, 12)
    if isinstance(value, (str, os.PathLike)):
        name = os.path.basename(os.fspath(value))
        tail = min(max(tail, len(name) + 2), 4 * limit)  # the name, its quote
    head = max(limit - 3 - tail, 12)
    return text[:head] + "..." + text[-tail:]
