"""A4 pages built with matplotlib: flowing text, real text tables and vector figures.

:class:`PageWriter` places blocks top-down on A4 figures and starts a new page when a
block does not fit. Every string is a text object in the PDF (TrueType fonts embedded,
``pdf.fonttype`` 42), so tables and numbers can be extracted and searched. The writer is
mutable while it builds; what leaves it is the finished PDF's bytes.
"""

from __future__ import annotations

import io
from datetime import datetime
from functools import lru_cache
from typing import Callable, NamedTuple, Sequence

import matplotlib
from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.figure import Figure
from matplotlib.font_manager import FontProperties
from matplotlib.lines import Line2D
from matplotlib.textpath import TextToPath

#: A4 portrait, inches.
PAGE_W_IN, PAGE_H_IN = 8.27, 11.69
MARGIN_IN = 0.75
TOP_IN, BOTTOM_IN = 0.85, 0.8
TEXT_W_PT = (PAGE_W_IN - 2 * MARGIN_IN) * 72.0
FONT = "DejaVu Sans"
BODY_PT = 9.0
SMALL_PT = 7.5
GREY = "0.35"

#: matplotlib settings for every page: embedded TrueType fonts, no clock in the file.
STYLE = {
    "pdf.fonttype": 42,
    "pdf.compression": 6,
    "font.family": FONT,
    "font.size": 8.0,
    "axes.titlesize": 8.5,
    "axes.labelsize": 8.0,
    "xtick.labelsize": 7.0,
    "ytick.labelsize": 7.0,
    "legend.fontsize": 7.0,
    "legend.framealpha": 0.9,
    "lines.linewidth": 1.0,
    "axes.grid": True,
    "grid.linewidth": 0.4,
    "grid.alpha": 0.5,
    "svg.hashsalt": "ikf",
    "path.simplify": True,
}


@lru_cache(maxsize=1)
def _measure() -> TextToPath:
    return TextToPath()


@lru_cache(maxsize=8192)
def _word_width_pt(word: str, size: float, weight: str, style: str) -> float:
    prop = FontProperties(family=FONT, size=size, weight=weight, style=style)
    width, _, _ = _measure().get_text_width_height_descent(word, prop, ismath=False)
    return float(width)


def text_width_pt(text: str, size: float, weight: str = "normal", style: str = "normal") -> float:
    """Width of ``text`` in the report's font at ``size`` pt, in points (unhinted, as in the PDF).

    Words are measured once each and joined by spaces (kerning across a space is ignored).
    """
    words = text.split(" ")
    space = _word_width_pt("a a", size, weight, style) - 2 * _word_width_pt("a", size, weight, style)
    return sum(_word_width_pt(w, size, weight, style) for w in words if w) + space * (len(words) - 1)


def wrap(text: str, size: float, width_pt: float = TEXT_W_PT, weight: str = "normal",
         style: str = "normal") -> list[str]:
    """Greedy word wrap of ``text`` to lines no wider than ``width_pt`` (measured)."""
    space = text_width_pt("a a", size, weight, style) - 2 * text_width_pt("a", size, weight, style)
    lines = []
    for paragraph in text.split("\n"):
        line, used = [], 0.0
        for word in paragraph.split(" "):
            width = text_width_pt(word, size, weight, style)
            if line and used + space + width > width_pt:
                lines.append(" ".join(line))
                line, used = [word], width
            else:
                used += (space if line else 0.0) + width
                line.append(word)
        lines.append(" ".join(line))
    return lines


class Rect(NamedTuple):
    """A region of a page in figure fractions: left, bottom, width, height."""

    left: float
    bottom: float
    width: float
    height: float

    def inset(self, left_in: float = 0.0, bottom_in: float = 0.0, right_in: float = 0.0,
              top_in: float = 0.0) -> "Rect":
        """The region shrunk by the given margins (inches), e.g. to leave room for labels."""
        dl, dr = left_in / PAGE_W_IN, right_in / PAGE_W_IN
        db, dt = bottom_in / PAGE_H_IN, top_in / PAGE_H_IN
        return Rect(self.left + dl, self.bottom + db, self.width - dl - dr, self.height - db - dt)

    def gridspec(self, fig: Figure, nrows: int = 1, ncols: int = 1, **kwargs):
        """A :class:`~matplotlib.gridspec.GridSpec` filling this region."""
        return fig.add_gridspec(nrows, ncols, left=self.left, right=self.left + self.width,
                                bottom=self.bottom, top=self.bottom + self.height, **kwargs)


#: ``draw(fig, rect)`` puts a figure's axes into ``rect`` (leaving room for its labels).
Drawer = Callable[[Figure, Rect], None]


class PageWriter:
    """Lays out a report on A4 pages.

    Parameters
    ----------
    header : str
        Running header, left side of every page but the first.
    """

    def __init__(self, header: str):
        self._header = header
        self._pages: list[tuple[Figure, str]] = []
        self._y = 0.0  # cursor, inches from the top of the current page
        self._section = ""
        self.figure_count = 0
        self.table_count = 0

    # -- pages -----------------------------------------------------------------------
    @property
    def page_count(self) -> int:
        """Pages so far."""
        return len(self._pages)

    def new_page(self) -> None:
        """Start a new page."""
        self._pages.append((Figure(figsize=(PAGE_W_IN, PAGE_H_IN)), self._section))
        self._y = TOP_IN

    def _room(self, height_in: float) -> None:
        """Start a new page unless ``height_in`` inches still fit on this one."""
        if not self._pages or self._y + height_in > PAGE_H_IN - BOTTOM_IN:
            self.new_page()

    @property
    def _fig(self) -> Figure:
        return self._pages[-1][0]

    def _text(self, x_in: float, text: str, size: float, **kwargs) -> None:
        self._fig.text(x_in / PAGE_W_IN, 1.0 - self._y / PAGE_H_IN, text, fontsize=size,
                       va="baseline", parse_math=False, **kwargs)

    # -- blocks ----------------------------------------------------------------------
    def section(self, title: str, new_page: bool = True) -> None:
        """A numbered top-level section with a large heading, on a new page by default."""
        self._section = title
        if new_page or not self._pages:
            self.new_page()
        else:
            self._room(1.2)
            self._y += 0.2
        self._y += 0.25
        self._text(MARGIN_IN, title, 14.0, weight="bold")
        self._y += 0.3

    def heading(self, title: str) -> None:
        """A sub-heading, kept with at least two lines of what follows."""
        self._room(0.75)
        self._y += 0.2
        self._text(MARGIN_IN, title, 10.5, weight="bold")
        self._y += 0.12

    def title_block(self, lines: Sequence[tuple[str, float, str]]) -> None:
        """Lines of ``(text, size_pt, weight)``, e.g. the first page's title."""
        for text, size, weight in lines:
            for line in wrap(text, size, weight=weight):
                self._room(size * 1.5 / 72)
                self._y += size * 1.45 / 72
                self._text(MARGIN_IN, line, size, weight=weight)
        self._y += 0.1

    def paragraph(self, text: str, size: float = BODY_PT, style: str = "normal",
                  color: str = "black", indent_in: float = 0.0, after_in: float = 0.08) -> None:
        """A wrapped paragraph; it may continue on the next page."""
        width = TEXT_W_PT - indent_in * 72
        for line in wrap(text, size, width, style=style):
            self._room(size * 1.45 / 72)
            self._y += size * 1.4 / 72
            self._text(MARGIN_IN + indent_in, line, size, style=style, color=color)
        self._y += after_in

    def bullets(self, items: Sequence[str], size: float = BODY_PT) -> None:
        """A bullet list."""
        for item in items:
            lines = wrap(item, size, TEXT_W_PT - 14)
            for k, line in enumerate(lines):
                self._room(size * 1.45 / 72)
                self._y += size * 1.4 / 72
                if k == 0:
                    self._text(MARGIN_IN, "\u2022", size)
                self._text(MARGIN_IN + 14 / 72, line, size)
            self._y += 0.03
        self._y += 0.06

    @staticmethod
    def _caption_height(text: str) -> float:
        """Height (inches) of a caption paragraph."""
        return len(wrap(text, SMALL_PT + 0.5)) * (SMALL_PT + 0.5) * 1.4 / 72 + 0.12

    def caption(self, label: str, text: str) -> None:
        """A caption line: bold label, then the text, small."""
        self.paragraph(f"{label}. {text}", size=SMALL_PT + 0.5, color="0.15", after_in=0.12)

    def figure(self, height_in: float, draw: Drawer, caption: str) -> None:
        """A vector figure ``height_in`` inches high across the text width, with a caption."""
        self._room(height_in + 0.08 + self._caption_height(f"Figure {self.figure_count + 1}. {caption}"))
        self.figure_count += 1
        top = 1.0 - self._y / PAGE_H_IN
        rect = Rect(MARGIN_IN / PAGE_W_IN, top - height_in / PAGE_H_IN,
                    1.0 - 2 * MARGIN_IN / PAGE_W_IN, height_in / PAGE_H_IN)
        draw(self._fig, rect)
        self._y += height_in + 0.08
        self.caption(f"Figure {self.figure_count}", caption)

    def table(self, headers: Sequence[str], rows: Sequence[Sequence[str]], caption: str,
              left_columns: int = 1, size: float = 8.0, wrap_columns: dict[int, float] | None = None) -> None:
        """A table of text cells with rules; the first ``left_columns`` left-aligned, the rest right.

        Cells of the columns in ``wrap_columns`` (index -> largest width as a fraction of
        the text width) are word-wrapped. Otherwise the font shrinks (to 6 pt at least)
        until the table fits the text width. A long table continues on the next page with
        its header repeated.
        """
        self.table_count += 1
        wrap_columns = wrap_columns or {}
        pad = 9.0
        while True:
            cells = [self._cells(row, size, wrap_columns, "bold" if i == 0 else "normal")
                     for i, row in enumerate([headers, *rows])]
            widths = [max(max(text_width_pt(line, size, "bold" if i == 0 else "normal") for line in c[j])
                          for i, c in enumerate(cells)) for j in range(len(headers))]
            if sum(widths) + pad * (len(widths) - 1) <= TEXT_W_PT or size <= 6.0:
                break
            size -= 0.25
        x = [MARGIN_IN * 72]
        for w in widths[:-1]:
            x.append(x[-1] + w + pad)
        line_in = size * 1.5 / 72
        right_pt = x[-1] + widths[-1]
        label = f"Table {self.table_count}"
        header_in = self._caption_height(f"{label}. {caption}") + max(len(c) for c in cells[0]) * line_in + 0.1
        rows_in = [line_in * max(len(c) for c in row) + 0.02 for row in cells[1:]]
        whole = header_in + sum(rows_in)
        # A short table is kept on one page; a long one needs its header and two rows.
        short = whole <= 0.6 * (PAGE_H_IN - TOP_IN - BOTTOM_IN)
        self._room(whole if short else header_in + sum(rows_in[:2]))
        self.caption(label, caption)
        self._table_header(cells[0], x, widths, left_columns, size, line_in, right_pt)
        for row in cells[1:]:
            height = line_in * max(len(c) for c in row) + 0.02
            if self._y + height > PAGE_H_IN - BOTTOM_IN:
                self.new_page()
                self._table_header(cells[0], x, widths, left_columns, size, line_in, right_pt)
            self._row(row, x, widths, left_columns, size, line_in)
            self._y += 0.02
        self._rule(x[0], right_pt, self._y + 0.45 * line_in - size / 72, 0.8)
        self._y += 0.22

    @staticmethod
    def _cells(row, size, wrap_columns, weight) -> list[list[str]]:
        """Each cell of ``row`` as its lines (wrapped in ``wrap_columns``)."""
        return [wrap(str(cell), size, wrap_columns[j] * TEXT_W_PT, weight=weight) if j in wrap_columns
                else str(cell).split("\n") for j, cell in enumerate(row)]

    def _table_header(self, header, x, widths, left_columns, size, line_in, right_pt) -> None:
        self._rule(x[0], right_pt, self._y, 0.8)
        self._row(header, x, widths, left_columns, size, line_in, weight="bold")
        self._rule(x[0], right_pt, self._y + 0.45 * line_in - size / 72, 0.5)
        self._y += 0.04

    def _row(self, row, x, widths, left_columns, size, line_in, weight="normal") -> None:
        """Draw one row whose cells are lists of lines; the cursor ends on its last line."""
        top = self._y
        for j, lines in enumerate(row):
            for k, line in enumerate(lines):
                self._y = top + (k + 1) * line_in
                if j < left_columns:
                    self._text(x[j] / 72, line, size, weight=weight, ha="left")
                else:
                    self._text((x[j] + widths[j]) / 72, line, size, weight=weight, ha="right")
        self._y = top + line_in * max(len(lines) for lines in row)

    def _rule(self, x0_pt: float, x1_pt: float, y_in: float, width: float) -> None:
        y = 1.0 - (y_in + 0.04) / PAGE_H_IN
        self._fig.add_artist(Line2D(
            [x0_pt / 72 / PAGE_W_IN, x1_pt / 72 / PAGE_W_IN], [y, y], color="black", linewidth=width))

    def space(self, inches: float) -> None:
        """Vertical space."""
        self._y += inches

    # -- output ----------------------------------------------------------------------
    def _decorate(self, date_text: str) -> None:
        """Running header and ``page i of n`` footer on every page."""
        n = len(self._pages)
        for i, (fig, section) in enumerate(self._pages, start=1):
            y_head = 1.0 - 0.45 / PAGE_H_IN
            if i > 1:
                fig.text(MARGIN_IN / PAGE_W_IN, y_head, self._header, fontsize=SMALL_PT, color=GREY,
                         parse_math=False)
                fig.text(1.0 - MARGIN_IN / PAGE_W_IN, y_head, section, fontsize=SMALL_PT, color=GREY,
                         ha="right", parse_math=False)
            fig.text(0.5, 0.4 / PAGE_H_IN, f"page {i} of {n}", fontsize=SMALL_PT, color=GREY,
                     ha="center", parse_math=False)
            fig.text(1.0 - MARGIN_IN / PAGE_W_IN, 0.4 / PAGE_H_IN, date_text, fontsize=SMALL_PT,
                     color=GREY, ha="right", parse_math=False)

    def finish(self, metadata: dict, date: datetime) -> bytes:
        """Decorate and write every page; the PDF's bytes.

        Parameters
        ----------
        metadata : dict
            PDF document information (Title, Author, Subject, Keywords).
        date : datetime
            Creation date written into the file (no clock is read).
        """
        self._decorate(date.strftime("%Y-%m-%d"))
        buffer = io.BytesIO()
        info = dict(metadata, CreationDate=date, ModDate=date)
        with PdfPages(buffer, metadata=info) as pdf:
            for fig, _ in self._pages:
                pdf.savefig(fig)
        return buffer.getvalue()


def styled(build: Callable[[], bytes]) -> bytes:
    """Run ``build`` with the report's matplotlib style (global settings restored after)."""
    with matplotlib.rc_context(STYLE):
        return build()
