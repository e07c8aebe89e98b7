"""Execute a jupytext notebook headless: .py (percent format) -> .ipynb -> papermill, with params.yaml sections.

    python -m cfb_lib.run_notebook notebooks/01_data.py reports/01_data.ipynb --sections contexts env data

Each named section of params.yaml is injected as one parameter of that name (a dict); `-p NAME VALUE`
adds scalar parameters (YAML-typed, e.g. a seed). Every injected name must be defined in the notebook's
`parameters` cell, otherwise the run stops with an error naming it (papermill itself only warns).
"""

from __future__ import annotations

import argparse
import ast
import os
import sys
import tempfile
from pathlib import Path

import yaml

from cfb_lib import common, config


def parameter_names(notebook) -> set[str]:
    """Names assigned in the cell tagged `parameters` of a notebook (nbformat object)."""
    cells = [c for c in notebook.cells if "parameters" in c.get("metadata", {}).get("tags", [])]
    if not cells:
        raise config.ConfigError("the notebook has no cell tagged 'parameters'")
    names: set[str] = set()
    for node in ast.walk(ast.parse(cells[0].source)):
        if isinstance(node, (ast.Assign, ast.AnnAssign)):
            for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                if isinstance(t, ast.Name):
                    names.add(t.id)
    return names


def build_parameters(notebook_path: str, sections: list[str], extra: list[tuple[str, str]],
                     params_path: str = "params.yaml") -> tuple[object, dict]:
    """(nbformat notebook, parameters dict); raises ConfigError for a name the parameters cell lacks."""
    import jupytext

    nb = jupytext.read(notebook_path)
    names = parameter_names(nb)
    params = config.load_params(params_path)
    values = {s: config.section(params, s) for s in sections}
    values.update({k: yaml.safe_load(v) for k, v in extra})
    unknown = sorted(set(values) - names)
    if unknown:
        raise config.ConfigError(
            f"params.yaml key {unknown[0]!r} is not a parameter of {notebook_path} "
            f"(its parameters cell defines: {', '.join(sorted(names))})")
    return nb, values


def scrub_paths(path: str | os.PathLike, root: str | os.PathLike, source: str) -> None:
    """Make an executed notebook machine-independent: paths under `root` become relative, and papermill's
    input_path names the jupytext source instead of the temporary .ipynb."""
    import json

    p = Path(path)
    nb = json.loads(p.read_text())
    meta = nb.get("metadata", {}).get("papermill", {})
    meta["input_path"], meta["output_path"] = source, str(p.relative_to(root)) if p.is_absolute() else str(p)
    text = json.dumps(nb, indent=1, ensure_ascii=False) + "\n"
    text = text.replace(str(Path(root).resolve()) + os.sep, "")
    common.atomic_write_text(p, text)


def run(notebook_path: str, output_path: str, sections: list[str], extra: list[tuple[str, str]],
        kernel: str, params_path: str = "params.yaml") -> None:
    import nbformat
    import papermill

    nb, values = build_parameters(notebook_path, sections, extra, params_path)
    out = Path(output_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, src = tempfile.mkstemp(suffix=".ipynb", prefix=f".{out.stem}.src.", dir=out.parent)
    os.close(fd)
    tmp_out = out.parent / f".{out.stem}.running.ipynb"
    try:
        nbformat.write(nb, src)
        try:
            papermill.execute_notebook(src, str(tmp_out), parameters=values, kernel_name=kernel, language="python",
                                       cwd=os.getcwd(), progress_bar=False, log_output=True)
        finally:
            if tmp_out.exists():  # keep the executed notebook, also when a cell failed
                os.replace(tmp_out, out)
                scrub_paths(out, os.getcwd(), notebook_path)
    finally:
        os.unlink(src)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("notebook")
    ap.add_argument("output")
    ap.add_argument("--sections", nargs="*", default=[], help="params.yaml sections to inject")
    ap.add_argument("-p", "--param", nargs=2, action="append", default=[], metavar=("NAME", "VALUE"))
    ap.add_argument("--kernel", default=os.environ.get("CFB_KERNEL", "cfb"), help="Jupyter kernel (default cfb)")
    ap.add_argument("--params-file", default="params.yaml")
    a = ap.parse_args(argv)
    try:
        run(a.notebook, a.output, a.sections, [tuple(p) for p in a.param], a.kernel, a.params_file)
    except config.ConfigError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
