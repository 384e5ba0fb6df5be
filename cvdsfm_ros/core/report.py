"""The paper-style comparison of several methods on one dataset: Markdown, JSON and HTML.

One row per method, like CVD-SfM's Tables I and II: coverage (estimated / input images) for
aerial, ground and all images, the Sim(3)-aligned position error (min / mean / max), the
absolute horizontal error median in the map frame (only where the method is georeferenced;
null otherwise, since an SfM model in its own frame has no absolute error), the mean
reprojection error and the runtime. The HTML page holds the table and each method's top-view
plot, embedded as base64 PNG so the page is one self-contained file.
"""

from __future__ import annotations

import base64
import html
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from cvdsfm_ros.core.types import AERIAL, GROUND


@dataclass
class MethodRow:
    """One method's evaluated result; ``evaluation`` is :meth:`EvalReport.to_dict`."""

    method: str
    label: str
    evaluation: Dict[str, Any]
    georeferenced: bool
    runtime_s: Optional[float] = None
    plot_path: Optional[Path] = None
    notes: List[str] = field(default_factory=list)
    extra: Dict[str, Any] = field(default_factory=dict)


def _num(v: Any) -> Optional[float]:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def summarize(row: MethodRow) -> Dict[str, Any]:
    """Return the table's fields of one row (None where undefined)."""
    ev = row.evaluation
    cov = ev.get('coverage') or {}
    al = ev.get('aligned_error_m') or {}
    ah = ev.get('absolute_horizontal_m') or {}
    n_in = ev.get('input') or 0
    return {
        'method': row.method,
        'label': row.label,
        'georeferenced': bool(row.georeferenced),
        'input': int(n_in),
        'estimated': int(ev.get('estimated') or 0),
        'registered': int(ev.get('registered') or 0),
        'coverage': {AERIAL: _num(cov.get(AERIAL)), GROUND: _num(cov.get(GROUND)),
                     'total': _num(cov.get('total'))},
        'registered_fraction': (int(ev.get('registered') or 0) / n_in) if n_in else None,
        'aligned_error_m': {k: _num(al.get(k)) for k in ('min', 'mean', 'max')},
        'absolute_horizontal_median_m': (_num(ah.get('median')) if row.georeferenced
                                         else None),
        'reprojection_px': _num(ev.get('reprojection_px')),
        'runtime_s': _num(row.runtime_s),
        'notes': list(row.notes),
    }


def comparison_dict(rows: Sequence[MethodRow], meta: Dict[str, Any],
                    include_evaluations: bool = True) -> Dict[str, Any]:
    """Everything as plain JSON values: the meta, one summary per method (+ full evaluation)."""
    methods = []
    for r in rows:
        s = summarize(r)
        s.update(r.extra)
        if include_evaluations:
            s['evaluation'] = r.evaluation
        methods.append(s)
    return {**meta, 'methods': methods}


def to_json(rows: Sequence[MethodRow], meta: Dict[str, Any]) -> str:
    """Return the comparison as strict JSON (null, never NaN)."""
    return json.dumps(comparison_dict(rows, meta), indent=2, allow_nan=False, default=str)


def _f(v: Optional[float], digits: int = 2) -> str:
    return '–' if v is None else f'{v:.{digits}f}'


def _pct(v: Optional[float]) -> str:
    return '–' if v is None else f'{100.0 * v:.1f}%'


HEADER = ('method', 'cov. aerial', 'cov. ground', 'cov. total', 'registered',
          'aligned err. min [m]', 'mean [m]', 'max [m]', 'abs. horiz. median [m]',
          'reproj. [px]', 'runtime [s]')


def table_cells(row: MethodRow) -> List[str]:
    """Return the text of one table row (same columns as :data:`HEADER`)."""
    s = summarize(row)
    al = s['aligned_error_m']
    abs_h = ('n/g' if not s['georeferenced'] else _f(s['absolute_horizontal_median_m']))
    return [s['label'], _pct(s['coverage'][AERIAL]), _pct(s['coverage'][GROUND]),
            _pct(s['coverage']['total']), f"{s['registered']}/{s['input']}",
            _f(al['min']), _f(al['mean']), _f(al['max']), abs_h, _f(s['reprojection_px'], 3),
            _f(s['runtime_s'], 1)]


def _legend(meta: Dict[str, Any]) -> str:
    parts = [f"dataset {meta.get('dataset', '?')}", f"{meta.get('images', '?')} images"]
    for key, text in (('features', 'features (cvdsfm rows)'), ('gps_input', 'GPS input')):
        if meta.get(key):
            parts.append(f'{text}: {meta[key]}')
    return '; '.join(parts)


FOOTNOTE = ('coverage = estimated / input images (any mode); registered = images registered '
            'by feature matching; aligned error after a Sim(3) (Umeyama) alignment to the '
            'ground truth; n/g = not georeferenced (the model\'s own frame: no absolute '
            'error); COLMAP rows: poses of the largest model.')


def render_markdown(rows: Sequence[MethodRow], meta: Dict[str, Any]) -> str:
    """Return the comparison table in Markdown with a legend and per-method notes."""
    lines = [f"## {meta.get('title', 'Comparison')}", '', _legend(meta), '',
             '| ' + ' | '.join(HEADER) + ' |',
             '|' + '|'.join(['---'] + ['---:'] * (len(HEADER) - 1)) + '|']
    lines += ['| ' + ' | '.join(table_cells(r)) + ' |' for r in rows]
    lines += ['', FOOTNOTE]
    for r in rows:
        for n in r.notes:
            lines.append(f'- {r.label}: {n}')
    return '\n'.join(lines) + '\n'


def _png_data_uri(path: Optional[Path]) -> Optional[str]:
    if path is None or not Path(path).is_file():
        return None
    data = base64.b64encode(Path(path).read_bytes()).decode('ascii')
    return f'data:image/png;base64,{data}'


_CSS = ('body{font-family:sans-serif;margin:2em;max-width:1400px}'
        'table{border-collapse:collapse}th,td{border:1px solid #bbb;padding:4px 8px}'
        'td{text-align:right}td:first-child{text-align:left}th{background:#eee}'
        'figure{display:inline-block;margin:1em;vertical-align:top}'
        'img{max-width:640px;border:1px solid #ccc}')


def render_html(rows: Sequence[MethodRow], meta: Dict[str, Any]) -> str:
    """Return a self-contained HTML page: the table, notes and each method's top view."""
    esc = html.escape
    title = esc(str(meta.get('title', 'Comparison')))
    out = ['<!DOCTYPE html>', '<html><head><meta charset="utf-8">',
           f'<title>{title}</title><style>{_CSS}</style></head><body>',
           f'<h1>{title}</h1>', f'<p>{esc(_legend(meta))}</p>', '<table>',
           '<tr>' + ''.join(f'<th>{esc(h)}</th>' for h in HEADER) + '</tr>']
    for r in rows:
        out.append('<tr>' + ''.join(f'<td>{esc(c)}</td>' for c in table_cells(r)) + '</tr>')
    out += ['</table>', f'<p><small>{esc(FOOTNOTE)}</small></p>', '<ul>']
    out += [f'<li>{esc(r.label)}: {esc(n)}</li>' for r in rows for n in r.notes]
    out.append('</ul>')
    for r in rows:
        uri = _png_data_uri(r.plot_path)
        body = (f'<img src="{uri}" alt="top view of {esc(r.label)}">' if uri
                else '<p>(no plot)</p>')
        out.append(f'<figure>{body}<figcaption>{esc(r.label)}</figcaption></figure>')
    out.append('</body></html>')
    return '\n'.join(out) + '\n'


def write_report(rows: Sequence[MethodRow], meta: Dict[str, Any],
                 out_dir: Path) -> Dict[str, Path]:
    """Write report.md, report.json and report.html into ``out_dir``; return their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {'md': out_dir / 'report.md', 'json': out_dir / 'report.json',
             'html': out_dir / 'report.html'}
    paths['md'].write_text(render_markdown(rows, meta))
    paths['json'].write_text(to_json(rows, meta))
    paths['html'].write_text(render_html(rows, meta))
    return paths
