"""The documentation's links resolve, the way GitHub renders them.

Every relative link and `#anchor` in README.md, CHANGELOG.md and docs/*.md must name a file that
exists in the repository and, for an anchor into a Markdown file, a heading of that file under
GitHub's slug rules (lower case; punctuation other than `-` and `_` dropped; each space a `-`; the
second and later headings with the same slug get `-1`, `-2`, ...). External http(s) links are not
checked. Every alert's `runbook_url` (deploy/prometheus/alerts.yml and the expected annotations in
alerts_test.yml) must resolve the same way, from the repository root, and be
`docs/runbooks.md#<alert name in lower case>`.

The checker is plain functions over a root folder, so the unit tests at the end run it on
temporary files and show that it flags what it should.
"""

from __future__ import annotations

import re
import unicodedata
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import unquote

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
ALERTS = REPO / "deploy" / "prometheus" / "alerts.yml"
ALERTS_TEST = REPO / "deploy" / "prometheus" / "alerts_test.yml"
RUNBOOKS = "docs/runbooks.md"

FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})")
ATX = re.compile(r"^ {0,3}(#{1,6})(?:[ \t]+(.*?))?(?:[ \t]+#+)?[ \t]*$")
SETEXT = re.compile(r"^ {0,3}(=+|-+)[ \t]*$")
CODE_SPAN = re.compile(r"(`+)(.+?)\1")
# [text](dest "title") and ![alt](dest); the text may hold one level of brackets ([`x`] etc.).
INLINE_LINK = re.compile(
    r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*(<[^>\n]*>|[^)\s]+)(?:\s+(?:\"[^\"]*\"|'[^']*'|\([^)]*\)))?\s*\)"
)
REFERENCE_DEF = re.compile(r"^ {0,3}\[[^\]]+\]:\s*(<[^>\n]*>|\S+)", re.MULTILINE)
HTML_ANCHOR = re.compile(r"<[a-zA-Z][^>]*\s(?:id|name)\s*=\s*[\"']([^\"']+)[\"']")
LIST_ITEM = re.compile(r"^ {0,3}([-*+]|\d+[.)])\s")
SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")
LINE_ANCHOR = re.compile(r"^L\d+(?:C\d+)?(?:-L\d+(?:C\d+)?)?$")


def documents(root: Path = REPO) -> list[Path]:
    """The files whose links are checked."""
    return [root / "README.md", root / "CHANGELOG.md", *sorted((root / "docs").glob("*.md"))]


def prose_lines(text: str) -> Iterator[tuple[int, str]]:
    """(line number, line) of every line outside fenced code blocks."""
    fence: str | None = None
    for number, line in enumerate(text.splitlines(), start=1):
        match = FENCE.match(line)
        if fence is None:
            if match:
                fence = match.group(1)
                continue
            yield number, line
        elif (
            match
            and match.group(1)[0] == fence[0]
            and len(match.group(1)) >= len(fence)
            and not line.strip().strip(fence[0])
        ):
            fence = None


def heading_text(line: str) -> str:
    """A heading's text as GitHub renders it: code spans keep their content, links their text,
    and HTML tags, images and emphasis markers go."""
    parts = []
    last = 0
    for match in CODE_SPAN.finditer(line):
        parts.append(strip_inline(line[last : match.start()]))
        parts.append(match.group(2))
        last = match.end()
    parts.append(strip_inline(line[last:]))
    return "".join(parts)


def strip_inline(text: str) -> str:
    text = re.sub(r"!\[([^\]]*)\]\([^)]*\)", r"\1", text)  # images: their alt text
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)  # links: their text
    text = re.sub(r"\[([^\]]*)\]\[[^\]]*\]", r"\1", text)  # reference links
    text = re.sub(r"<[^>]+>", "", text)  # HTML tags
    text = re.sub(r"(?<!\w)[*_]+|[*_]+(?!\w)", "", text)  # emphasis markers
    return text


def slug(text: str) -> str:
    """GitHub's heading slug (github-slugger) of a heading's rendered text."""
    kept = (
        ch
        for ch in text.strip().lower()
        if ch in "-_ " or unicodedata.category(ch)[0] in "LNM" or unicodedata.category(ch) == "Pc"
    )
    return "".join(kept).replace(" ", "-")


def underlines(line: str, previous: str) -> bool:
    """Whether `line` is a setext underline (`===` or `---`) making `previous` a heading."""
    return bool(
        SETEXT.match(line)
        and previous.strip()
        and not previous.startswith((" " * 4, "\t", "|"))
        and not ATX.match(previous)
        and not LIST_ITEM.match(previous)
    )


def anchors(path: Path) -> set[str]:
    """Every anchor a Markdown file defines: its headings' slugs, duplicates numbered, and the
    ids and names of HTML elements."""
    seen: dict[str, int] = {}
    found: set[str] = set()

    def add(base: str) -> None:
        result = base
        while result in seen:
            seen[base] += 1
            result = f"{base}-{seen[base]}"
        seen[result] = 0
        found.add(result)

    previous = ""
    for _, line in prose_lines(path.read_text(encoding="utf-8")):
        atx = ATX.match(line)
        if atx:
            add(slug(heading_text(atx.group(2) or "")))
        elif underlines(line, previous):
            add(slug(heading_text(previous.strip())))
        found.update(HTML_ANCHOR.findall(line))
        previous = line
    return found


def links(path: Path) -> Iterator[tuple[int, str]]:
    """(line number, destination) of every inline link, image and reference definition outside
    code."""
    for number, line in prose_lines(path.read_text(encoding="utf-8")):
        prose = CODE_SPAN.sub(lambda m: " " * len(m.group(0)), line)
        for match in INLINE_LINK.finditer(prose):
            yield number, match.group(1).strip("<>")
        for match in REFERENCE_DEF.finditer(prose):
            yield number, match.group(1).strip("<>")


def resolve(target: str, source: Path, root: Path) -> str | None:
    """Why `target`, linked from `source` (or from the root when `source` is a folder), does not
    resolve; None when it does or is external."""
    if SCHEME.match(target):
        return None  # http(s), mailto and other external links are not checked
    path_part, _, anchor = target.partition("#")
    path_part = unquote(path_part)
    base = source if source.is_dir() else source.parent
    if not path_part:
        file = source
    elif path_part.startswith("/"):
        file = root / path_part.lstrip("/")
    else:
        file = base / path_part
    resolved = file.resolve()
    try:
        resolved.relative_to(root.resolve())
    except ValueError:
        return f"{path_part} is outside the repository"
    if not resolved.exists():
        return f"{path_part} does not exist"
    if not anchor:
        return None
    anchor = unquote(anchor)
    if resolved.is_file() and resolved.suffix.lower() in (".md", ".markdown"):
        if anchor not in anchors(resolved):
            name = resolved.relative_to(root.resolve())
            return f"no heading with the anchor #{anchor} in {name}"
        return None
    if resolved.is_file() and LINE_ANCHOR.match(anchor):
        return None
    return f"#{anchor} points into {path_part}, which is not a Markdown file"


def broken_links(files: list[Path], root: Path) -> list[str]:
    """'FILE:LINE: TARGET: why' for every link of `files` that does not resolve."""
    problems = []
    for path in files:
        for number, target in links(path):
            why = resolve(target, path, root)
            if why:
                problems.append(f"{path.relative_to(root)}:{number}: {target}: {why}")
    return problems


def runbook_urls(alerts: Path, alerts_test: Path) -> Iterator[tuple[str, str, str]]:
    """(where, alert name, runbook_url) of every alert rule and every expected alert."""
    rules = yaml.safe_load(alerts.read_text(encoding="utf-8"))
    for group in rules["groups"]:
        for rule in group["rules"]:
            if "alert" in rule:
                url = rule.get("annotations", {}).get("runbook_url", "")
                yield alerts.name, rule["alert"], url
    tests = yaml.safe_load(alerts_test.read_text(encoding="utf-8"))
    for test in tests.get("tests", []):
        for case in test.get("alert_rule_test", []):
            for expected in case.get("exp_alerts") or []:
                url = expected.get("exp_annotations", {}).get("runbook_url", "")
                yield alerts_test.name, case["alertname"], url


def broken_runbook_urls(alerts: Path, alerts_test: Path, root: Path) -> list[str]:
    problems = []
    for where, alert, url in runbook_urls(alerts, alerts_test):
        expected = f"{RUNBOOKS}#{alert.lower()}"
        if url != expected:
            problems.append(f"{where}: {alert}: runbook_url {url!r}, expected {expected!r}")
            continue
        why = resolve(url, root, root)
        if why:
            problems.append(f"{where}: {alert}: {url}: {why}")
    return problems


def test_the_documents_exist() -> None:
    missing = [str(p.relative_to(REPO)) for p in documents() if not p.is_file()]
    assert not missing, f"missing: {missing}"
    assert len(documents()) > 3, "docs/ has no pages"


@pytest.mark.parametrize("document", documents(), ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_and_anchor_resolves(document: Path) -> None:
    problems = broken_links([document], REPO)
    assert not problems, "broken links:\n" + "\n".join(problems)


def test_every_alert_has_a_runbook_that_resolves() -> None:
    urls = list(runbook_urls(ALERTS, ALERTS_TEST))
    assert {alert for _, alert, _ in urls}, "no alerts found"
    problems = broken_runbook_urls(ALERTS, ALERTS_TEST, REPO)
    assert not problems, "broken runbook_urls:\n" + "\n".join(problems)


def test_every_runbook_section_belongs_to_an_alert() -> None:
    alerts = {alert.lower() for _, alert, _ in runbook_urls(ALERTS, ALERTS_TEST)}
    text = (REPO / RUNBOOKS).read_text(encoding="utf-8")
    sections = {
        slug(heading_text(m.group(2)))
        for _, line in prose_lines(text)
        if (m := ATX.match(line)) and m.group(1) == "##"
    }
    assert sections <= alerts, f"runbook sections without an alert: {sorted(sections - alerts)}"


# The checker itself, on temporary files: it must flag what is broken and nothing else.


@pytest.mark.parametrize(
    ("heading", "expected"),
    [
        ("RewardServerHighErrorRate", "rewardserverhigherrorrate"),
        ("Runbook: RewardServerHighErrorRate", "runbook-rewardserverhigherrorrate"),
        ("ViT-B/32 on the CPU provider", "vit-b32-on-the-cpu-provider"),
        ("OpenVINO's model cache", "openvinos-model-cache"),
        ("Precision: fp32, fp16 and int8", "precision-fp32-fp16-and-int8"),
        ("Batching, `--threads` and CPU limits", "batching---threads-and-cpu-limits"),
        ("The `reward-head` binary", "the-reward-head-binary"),
        ("**Bold** and _emphasis_ and snake_case", "bold-and-emphasis-and-snake_case"),
        ("[A link](other.md) here", "a-link-here"),
        ("Ünïcode straße", "ünïcode-straße"),
    ],
)
def test_slug_follows_githubs_rules(heading: str, expected: str) -> None:
    assert slug(heading_text(heading)) == expected


def write(root: Path, name: str, text: str) -> Path:
    path = root / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def test_the_checker_flags_a_broken_link_and_a_broken_anchor(tmp_path: Path) -> None:
    write(tmp_path, "docs/other.md", "# Other\n\n## A section\n\n## A section\n\nSetext\n------\n")
    write(tmp_path, "picture.png", "")
    page = write(
        tmp_path,
        "docs/page.md",
        "# Page\n\n"
        "Good: [other](other.md), [section](other.md#a-section), [second](other.md#a-section-1),\n"
        "[setext](other.md#setext), [self](#page), ![pic](../picture.png), [web](https://x.invalid/#y).\n"
        "Broken file: [gone](missing.md).\n"
        "Broken anchor: [nope](other.md#no-such-section).\n"
        "`[in code](missing-too.md)` is not a link.\n"
        "```\n[in a fence](missing-as-well.md)\n```\n",
    )
    problems = broken_links([page], tmp_path)
    assert problems == [
        "docs/page.md:5: missing.md: missing.md does not exist",
        (
            "docs/page.md:6: other.md#no-such-section: no heading with the anchor"
            " #no-such-section in docs/other.md"
        ),
    ], problems


def test_the_checker_flags_links_out_of_the_repository_and_anchors_into_other_files(
    tmp_path: Path,
) -> None:
    write(tmp_path, "main.rs", "fn main() {}\n")
    page = write(
        tmp_path,
        "README.md",
        "[up](../outside.md) [line](main.rs#L1) [bad](main.rs#main) [dup](#x-2)\n\n# X\n\n# X\n",
    )
    problems = broken_links([page], tmp_path)
    assert len(problems) == 3, problems
    assert "outside the repository" in problems[0]
    assert "not a Markdown file" in problems[1]
    assert "#x-2" in problems[2]


def test_the_runbook_check_flags_a_wrong_and_a_dangling_runbook_url(tmp_path: Path) -> None:
    write(tmp_path, RUNBOOKS, "# Runbooks\n\n## RewardServerA\n\ntext\n")
    alerts = write(
        tmp_path,
        "alerts.yml",
        yaml.safe_dump(
            {
                "groups": [
                    {
                        "name": "g",
                        "rules": [
                            {
                                "alert": "RewardServerA",
                                "annotations": {"runbook_url": f"{RUNBOOKS}#rewardservera"},
                            },
                            {
                                "alert": "RewardServerB",
                                "annotations": {"runbook_url": f"{RUNBOOKS}#rewardserverb"},
                            },
                            {
                                "alert": "RewardServerC",
                                "annotations": {"runbook_url": "README.md#runbook-c"},
                            },
                        ],
                    }
                ]
            }
        ),
    )
    alerts_test = write(tmp_path, "alerts_test.yml", "tests: []\n")
    problems = broken_runbook_urls(alerts, alerts_test, tmp_path)
    assert len(problems) == 2, problems
    assert problems[0].startswith("alerts.yml: RewardServerB:") and "no heading" in problems[0]
    assert problems[1].startswith("alerts.yml: RewardServerC: runbook_url 'README.md#runbook-c'")
