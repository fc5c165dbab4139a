"""The template package as a stage input: the ``template`` raw folder of the workspace
(``Raw("template", optional=True)``), read and validated by
:func:`capture_pipeline.exchange.template.read_template`, or the bundled ICT template when
the workspace names none.

``read_template`` reads a folder on disk; a raw input is a :class:`RawFolder` (files by
relative name, bytes as hashed by the runner), so its files are written into a private
temporary folder first and any error line names the raw folder's location, not the
temporary one.  (The same helper lives in ``stages/blend/template_input.py``: stages share
code only through ``capture_pipeline/schemas``; it belongs in ``exchange/template.py`` as a
``read_template`` over a RawFolder, which would change the simulator cache key, see the
stage docs.)
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from capture_pipeline.errors import InputError
from capture_pipeline.schemas.template import Template


def load_template(folder) -> Template:
    """The validated template of a raw ``template`` folder, or the default when None."""
    from capture_pipeline.exchange.template import default_template, read_template

    if folder is None:
        return default_template()
    with tempfile.TemporaryDirectory(prefix="template-") as td:
        for rel in folder.files():
            if "/" in rel:  # a template package is one flat folder
                continue
            (Path(td) / rel).write_bytes(folder.read_bytes(rel))
        try:
            return read_template(td)
        except InputError as e:
            raise InputError(str(e).replace(str(Path(td)), str(folder.location))) from None
