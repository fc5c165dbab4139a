"""File formats of the pipeline: images (PNG/JPEG/EXR), meshes (OBJ), audio (WAV).

Every reader/writer here works on bytes or paths and returns plain numpy arrays; the
maths modules never touch files.  See :mod:`.images`, :mod:`.mesh`, :mod:`.audio`.
"""
