"""Progress bars for the long commands (`evaluate`, `profile`, `export`), drawn by tqdm on stderr.

On a terminal the bar redraws in place; in a log (CI, `nohup`) it writes a line at most every
30 s, so a 40-minute sweep leaves a few dozen lines, not thousands.
"""

from __future__ import annotations

import sys

from tqdm import tqdm


def bar(total: int, desc: str, unit: str) -> tqdm:
    tty = sys.stderr.isatty()
    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        file=sys.stderr,
        mininterval=0.5 if tty else 30.0,
        dynamic_ncols=tty,
    )


class Progress:
    """`progress(i, n, label)`: the benchmarks' callback; one bar per label, closed at i == n."""

    def __init__(self) -> None:
        self._bars: dict[str, tqdm] = {}

    def __call__(self, i: int, n: int, label: str) -> None:
        b = self._bars.get(label)
        if b is None or b.total != n:
            if b is not None:
                b.close()
            b = self._bars[label] = bar(n, label, "it")
        b.update(i - b.n)
        if i >= n:
            b.close()
            del self._bars[label]


class Stages:
    """A bar over a fixed number of named stages (an export's graphs); nothing drawn when `on` is
    false, so library callers get no output."""

    def __init__(self, total: int, desc: str, on: bool = True) -> None:
        self._bar = bar(total, desc, "stage") if on else None

    def done(self, stage: str) -> None:
        if self._bar is not None:
            self._bar.set_postfix_str(stage, refresh=False)
            self._bar.update(1)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
