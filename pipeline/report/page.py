"""The report's page: a list of ``Section``s of blocks (text, table, figure), rendered by ``markdown``
and ``to_html`` from the same blocks, so the two pages never disagree; ``write`` puts both, the
figures and the JSON documents into the report folder. The sections themselves are in
``pipeline.report.sections``; where their numbers come from (MLflow) is ``pipeline.tracking.discovery``.
"""

import html
import json
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.results import write_text

Block = tuple[str, Any]  # ("text", str) | ("code", str) | ("table", (header, rows)) | ("figure", (path, caption))


@dataclass
class Section:
    title: str
    blocks: list[Block] = field(default_factory=list)

    def text(self, s: str) -> None:
        self.blocks.append(("text", s))

    def code(self, s: str) -> None:
        """Verbatim text (a prompt, an answer), quoted as it is."""
        self.blocks.append(("code", s))

    def table(self, header: list[str], rows: list[list[Any]]) -> None:
        self.blocks.append(("table", (header, rows)))

    def figure(self, path: Path, caption: str) -> None:
        self.blocks.append(("figure", (path, caption)))

    def figures_present(self, directory: Path, named: tuple[tuple[str, str], ...]) -> None:
        """The (file name, caption) figures that ``directory`` holds; an experiment may not draw them all."""
        for name, caption in named:
            if (directory / name).exists():
                self.figure(directory / name, caption)


def fmt(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return {True: "yes", False: "no", None: "–"}[v]
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


# ---------------------------------------------------------------------------------------- rendering
def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _md_code(value: str) -> str:
    fence = "````" if "```" in value else "```"
    return f"\n{fence}text\n{value}\n{fence}\n"


def _md_table(value: tuple[list[str], list[list[Any]]]) -> str:
    header, rows = value
    lines = ["\n| " + " | ".join(_cell(h) for h in header) + " |\n|" + "---|" * len(header) + "\n"]
    return "".join(lines + ["| " + " | ".join(_cell(fmt(c)) for c in row) + " |\n" for row in rows])


def _blocks(sections: list[Section], heading: Callable[[str], str],
            render: dict[str, Callable[[Any], str]]) -> list[str]:
    """Every section's heading, then each of its blocks by the renderer of its kind: the one walk both
    pages take, so they never disagree."""
    out = []
    for s in sections:
        out.append(heading(s.title))
        out += [render[kind](value) for kind, value in s.blocks]
    return out


def markdown(title: str, sections: list[Section], figures: dict[Path, str]) -> str:
    def figure(value: tuple[Path, str]) -> str:
        path, caption = value
        return f"\n![{caption}]({figures[path]})\n\n*{caption}*\n"

    render = {"text": lambda value: f"\n{value}\n", "code": _md_code, "table": _md_table, "figure": figure}
    return "".join([f"# {title}\n", *_blocks(sections, lambda t: f"\n## {t}\n", render)])


def _emphasis(text: str) -> str:
    text = re.sub(r"\*\*([^*\s][^*]*)\*\*", r"<strong>\1</strong>", text)
    return re.sub(r"\*([^*\s][^*]*)\*", r"<em>\1</em>", text)


def _inline(text: str) -> str:
    """The Markdown text's `code` spans as <code>, **strong** as <strong> and *emphasis* as <em> in HTML."""
    parts = html.escape(text).split("`")
    return "".join(f"<code>{p}</code>" if i % 2 else _emphasis(p) for i, p in enumerate(parts))


def _html_table(value: tuple[list[str], list[list[Any]]]) -> str:
    header, rows = value
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    cells = "".join("<tr>" + "".join(f"<td>{_inline(fmt(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{cells}</tbody></table>"


def to_html(title: str, sections: list[Section], figures: dict[Path, str]) -> str:
    def figure(value: tuple[Path, str]) -> str:
        path, caption = value
        return (f'<figure><img src="{html.escape(figures[path])}" alt="{html.escape(caption)}">'
                f"<figcaption>{html.escape(caption)}</figcaption></figure>")

    render = {"text": lambda value: f"<p>{_inline(value)}</p>",
              "code": lambda value: f"<pre>{html.escape(value)}</pre>", "table": _html_table, "figure": figure}
    body = [f"<h1>{html.escape(title)}</h1>", *_blocks(sections, lambda t: f"<h2>{html.escape(t)}</h2>", render)]
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}"
             "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px;"
             "font-size:90%}th{background:#f3f3f3}img{max-width:100%}figcaption{font-style:italic;"
             "font-size:90%}code{background:#f3f3f3;padding:0 3px}"
             "pre{background:#f6f6f6;padding:.5em;white-space:pre-wrap}")
    return (f"<!DOCTYPE html>\n<html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")


def write(out_dir: Path, title: str, sections: list[Section], extra: dict[str, dict]) -> list[Path]:
    """report.md, report.html, figures/ (copied) and the JSON files of ``extra`` into ``out_dir``."""
    figdir = out_dir / "figures"
    if figdir.exists():
        shutil.rmtree(figdir)
    figdir.mkdir(parents=True)
    figures: dict[Path, str] = {}
    for s in sections:
        for kind, value in s.blocks:
            if kind == "figure":
                name = f"{len(figures):02d}_{value[0].name}"
                shutil.copy(value[0], figdir / name)
                figures[value[0]] = f"figures/{name}"
    paths = [out_dir / "report.md", out_dir / "report.html"]
    write_text(paths[0], markdown(title, sections, figures))
    write_text(paths[1], to_html(title, sections, figures))
    for name, doc in extra.items():
        write_text(out_dir / name, json.dumps(doc, indent=1, sort_keys=True) + "\n")
        paths.append(out_dir / name)
    return paths + sorted(figdir.iterdir())
