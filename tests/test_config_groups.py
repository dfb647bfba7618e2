"""SimConfig's fields are grouped by concern (time grid and arithmetic, law and loop options,
outputs): every field is documented under exactly one heading of its docstring and in one
row of the table of docs/design.md §3, the same group in both. Pure text: no JAX program."""
import dataclasses
import re
from pathlib import Path

from ftibvs_jax.config import SimConfig

ROOT = Path(__file__).resolve().parents[1]
GROUPS = ("time grid and arithmetic", "law and loop options", "outputs")


def docstring_groups(doc: str) -> dict:
    """{heading (lower case): [field, ...]} from the ``Attributes: <heading>`` sections."""
    out, cur = {}, None
    for line in doc.splitlines():
        if m := re.match(r"^    Attributes: (.+)$", line):
            cur = out.setdefault(m.group(1).strip().lower(), [])
        elif m := re.match(r"^      (\w+): ", line):
            if cur is not None:
                cur.append(m.group(1))
        elif line.strip() and not line.startswith("      "):
            cur = None                       # a paragraph at the docstring's own indent ends a section
    return out


def design_groups(text: str) -> dict:
    """{group: [field, ...]} from the rows of the field table of design §3."""
    sec = text.split("## 3. ", 1)[1].split("\n## ", 1)[0]
    out = {}
    for line in sec.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0] in GROUPS:
            out[cells[0]] = re.findall(r"`(\w+)`", cells[1])
    return out


def _check(groups: dict) -> None:
    fields = [f.name for f in dataclasses.fields(SimConfig)]
    assert sorted(groups) == sorted(GROUPS)
    listed = [f for names in groups.values() for f in names]
    assert sorted(listed) == sorted(fields), (
        f"missing: {sorted(set(fields) - set(listed))}, twice or unknown: "
        f"{sorted({f for f in listed if listed.count(f) > 1 or f not in fields})}")


def test_every_simconfig_field_is_documented_under_exactly_one_heading():
    doc, design = docstring_groups(SimConfig.__doc__), design_groups((ROOT / "docs" / "design.md").read_text())
    _check(doc)
    _check(design)
    assert {g: sorted(v) for g, v in doc.items()} == {g: sorted(v) for g, v in design.items()}


def test_the_check_sees_a_missing_or_doubled_field():
    doc = docstring_groups(SimConfig.__doc__)
    for bad in ({**doc, "outputs": doc["outputs"][1:]},
                {**doc, "outputs": doc["outputs"] + ["dt"]}):
        try:
            _check(bad)
        except AssertionError:
            continue
        raise AssertionError(f"not caught: {bad}")
