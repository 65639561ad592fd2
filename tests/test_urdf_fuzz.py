"""Structure-level URDF fuzzing: descriptions of example-robot-data arms, each mutated into
an invalid one (a misspelt link, a cycle, a link with two parents, duplicate names, a
dropped element, wrong counts of numbers, limits out of bounds, broken XML, xacro), 2400
cases. Every one must end in one :class:`CalibrationError` line that names the file,
within a second (a hang fails the case, not the CI run), and none may load as a robot."""

from __future__ import annotations

import re
import signal
import sysconfig
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from casadical.errors import CalibrationError
from casadical.io import load_robot

ROBOTS = Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
CHAINS = {
    ROBOTS / "ur_description/urdf/ur5_robot.urdf": ("base_link", "tool0"),
    ROBOTS / "panda_description/urdf/panda.urdf": (None, "panda_hand_tcp"),
    ROBOTS / "kinova_description/robots/kinova.urdf": (None, "j2s6s200_end_effector"),
    ROBOTS / "z1_description/urdf/z1.urdf": (None, None),
}
SOURCES = list(CHAINS)
CASES_PER_KIND = 50


@contextmanager
def deadline(seconds: float):
    """Fail, rather than hang, when a load takes longer than ``seconds``."""

    def fire(signum, frame):
        raise TimeoutError(f"no answer within {seconds} s")

    previous = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _names(text: str, tag: str) -> list[str]:
    return re.findall(rf'<{tag}\s+name="([^"]+)"', text)


def _mutations(text: str, rng: np.random.Generator):
    """(kind, mutated text) pairs, each invalid by construction."""
    links, joints = _names(text, "link"), _names(text, "joint")
    parents = re.findall(r'<parent\s+link="([^"]+)"', text)
    pick = lambda xs: xs[int(rng.integers(len(xs)))]  # noqa: E731
    p = pick(parents)
    yield "misspelt parent", text.replace(f'<parent link="{p}"', f'<parent link="{p}_x"', 1)
    a, b = pick(links), pick(links)
    yield (
        "two parents",
        text.replace(
            "</robot>",
            f'<joint name="fuzz_{a}" type="fixed"><parent link="{b}"/><child link="{links[-1]}"/></joint></robot>',
        ),
    )
    yield (
        "cycle",
        text.replace(
            "</robot>",
            f'<joint name="fuzz_c" type="fixed"><parent link="{links[-1]}"/><child link="{links[0]}"/></joint></robot>',
        ),
    )
    j = pick(joints)
    yield (
        "duplicate joint",
        text.replace(
            "</robot>", re.search(rf'<joint\s+name="{re.escape(j)}".*?</joint>', text, re.S).group(0) + "</robot>"
        ),
    )
    lk = pick(links)
    yield "duplicate link", text.replace("</robot>", f'<link name="{lk}"/></robot>')
    yield (
        "undeclared child",
        text.replace(
            "</robot>",
            f'<joint name="fuzz_u" type="fixed"><parent link="{lk}"/>'
            f'<child link="nowhere_{int(rng.integers(1e6))}"/></joint></robot>',
        ),
    )
    cut = int(rng.integers(len(text) // 2, len(text) - 10))
    yield "truncated", text[:cut]
    origins = [m.start(1) for m in re.finditer(r'<origin[^>]*?(xyz="[^"]*")', text)]
    if origins:
        k = pick(origins)
        end = text.index('"', k + 5)
        which = int(rng.integers(3))
        value = ["1 2 3 4", "0.1 0.2", f"1e{int(rng.integers(7, 300))} 0 0"][which]
        yield "origin numbers", text[:k] + f'xyz="{value}' + text[end:]
    rpys = [m.start(1) for m in re.finditer(r'<origin[^>]*?(rpy="[^"]*")', text)]
    if rpys:
        k = pick(rpys)
        end = text.index('"', k + 5)
        yield "rpy numbers", text[:k] + f'rpy="{pick(["0 0", "0 0 0 0", "a b c", "nan 0 0"])}' + text[end:]
    limits = [m.start() for m in re.finditer(r'upper="[^"]*"', text)]
    if limits:
        k = pick(limits)
        end = text.index('"', k + 7)
        yield "limit", text[:k] + f'upper="{pick(["1e10", "nan", "-1e10", "inf"])}' + text[end:]
    yield "xacro", text.replace("</robot>", '<xacro:include filename="$(find x)/y.xacro"/></robot>')


def _cases():
    rng = np.random.default_rng(2026)
    for src in SOURCES:
        text = re.sub(r"<!--.*?-->", "", src.read_text(), flags=re.S)  # a mutation in a comment is none
        for _ in range(CASES_PER_KIND + 10):
            yield from ((src, kind, mutated) for kind, mutated in _mutations(text, rng))


def test_every_mutated_urdf_is_refused_in_one_line_within_a_second(tmp_path):
    assert all(src.exists() for src in SOURCES), "example-robot-data is not installed where expected"
    load_robot(SOURCES[0], *CHAINS[SOURCES[0]])  # the parser's imports, outside the deadline
    counts: dict[str, int] = {}
    failures = []
    for k, (src, kind, text) in enumerate(_cases()):
        name = src.name
        path = tmp_path / f"c{k}.urdf"
        path.write_text(text)
        try:
            with deadline(1.0):
                robot = load_robot(path, *CHAINS[src])
            failures.append((name, kind, f"loaded as a {robot.n}-joint robot"))
        except CalibrationError as e:
            msg = str(e)
            if str(path) not in msg or "\n" in msg:
                failures.append((name, kind, f"message {msg!r}"))
        except Exception as e:  # a traceback, a hang
            failures.append((name, kind, f"{type(e).__name__}: {e}"))
        counts[kind] = counts.get(kind, 0) + 1
        path.unlink()
    assert sum(counts.values()) >= 2000, counts
    assert not failures, failures[:10]


@pytest.mark.parametrize("src", SOURCES, ids=lambda p: p.name)
def test_the_unmutated_sources_load(src):
    assert load_robot(src, *CHAINS[src]).n >= 6
