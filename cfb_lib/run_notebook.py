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


class NotebookError(RuntimeError):
    """The notebook, its kernel or its execution failed; reported as one message, without a traceback."""


def scrub_paths(path: str | os.PathLike, root: str | os.PathLike, source: str) -> None:
    """Make an executed notebook machine-independent: paths under `root` become relative, and papermill's
    input_path names the jupytext source instead of the temporary .ipynb. An output outside `root` keeps
    its own path."""
    import json

    p = Path(path)
    nb = json.loads(p.read_text())
    meta = nb.get("metadata", {}).get("papermill", {})
    root_abs = Path(root).resolve()
    shown = str(p)
    if p.is_absolute() and p.resolve().is_relative_to(root_abs):
        shown = str(p.resolve().relative_to(root_abs))
    meta["input_path"], meta["output_path"] = source, shown
    text = json.dumps(nb, indent=1, ensure_ascii=False) + "\n"
    text = text.replace(str(root_abs) + os.sep, "")
    common.atomic_write_text(p, text)


def clean_stale(output_path: str | os.PathLike) -> list[Path]:
    """Delete the temporary notebooks (.<stem>.src.*.ipynb, .<stem>.running.ipynb) that an earlier run of the
    same output left behind when it was killed; returns the deleted paths."""
    out = Path(output_path)
    stale = sorted(out.parent.glob(f".{out.stem}.src.*.ipynb")) + [out.parent / f".{out.stem}.running.ipynb"]
    stale = [p for p in stale if p.is_file()]
    for p in stale:
        p.unlink()
    return stale


def check_kernel(kernel: str) -> None:
    """Raise NotebookError where the Jupyter kernel `kernel` is not installed."""
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    ksm = KernelSpecManager()
    try:
        ksm.get_kernel_spec(kernel)
    except NoSuchKernel:
        known = ", ".join(sorted(ksm.find_kernel_specs())) or "none"
        raise NotebookError(f"Jupyter kernel {kernel!r} is not installed (installed kernels: {known}); "
                            "`make setup` registers the `cfb` kernel, or pass --kernel NAME") from None


def _keep(tmp_out: Path, out: Path, source: str, strict: bool = True) -> None:
    """Move the executed notebook into place and scrub its paths; with strict=False (while another error is
    being raised) a scrubbing failure is only reported, so that it never hides the real error."""
    if not tmp_out.exists():
        return
    os.replace(tmp_out, out)
    try:
        scrub_paths(out, os.getcwd(), source)
    except Exception as e:  # noqa: BLE001
        if strict:
            raise
        print(f"warning: could not scrub the paths of {out} ({type(e).__name__}: {e})", file=sys.stderr)


def run(notebook_path: str, output_path: str, sections: list[str], extra: list[tuple[str, str]],
        kernel: str, params_path: str = "params.yaml") -> None:
    """Execute `notebook_path` (jupytext .py) into `output_path` with the given params.yaml sections.

    A missing notebook or kernel raises NotebookError; a failing cell raises NotebookError naming it, after
    the executed notebook (with the error in it) has been written to `output_path`.
    """
    import nbformat
    import papermill

    if not Path(notebook_path).is_file():
        raise NotebookError(f"notebook {notebook_path} not found")
    check_kernel(kernel)
    nb, values = build_parameters(notebook_path, sections, extra, params_path)
    out = Path(output_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    for p in clean_stale(out):
        print(f"removed {p}, left by an interrupted run", file=sys.stderr)
    fd, src = tempfile.mkstemp(suffix=".ipynb", prefix=f".{out.stem}.src.", dir=out.parent)
    os.close(fd)
    tmp_out = out.parent / f".{out.stem}.running.ipynb"
    try:
        nbformat.write(nb, src)
        try:
            papermill.execute_notebook(src, str(tmp_out), parameters=values, kernel_name=kernel, language="python",
                                       cwd=os.getcwd(), progress_bar=False, log_output=True)
        except papermill.PapermillExecutionError as e:
            _keep(tmp_out, out, notebook_path, strict=False)  # keep the executed notebook, with the error
            raise NotebookError(f"{notebook_path} failed in cell {e.exec_count}: {e.ename}: {e.evalue} "
                                f"(executed notebook with the traceback: {out})") from e
        except BaseException:
            _keep(tmp_out, out, notebook_path, strict=False)
            raise
        _keep(tmp_out, out, notebook_path)
    finally:
        if os.path.exists(src):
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
    # Headless, every progress-bar refresh is a kernel message that papermill handles and saves; at tqdm's
    # default 0.1 s this cost the executing process a third of a core beside a fast training loop.
    os.environ.setdefault("TQDM_MININTERVAL", "10")
    try:
        run(a.notebook, a.output, a.sections, [tuple(p) for p in a.param], a.kernel, a.params_file)
    except (config.ConfigError, NotebookError) as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
