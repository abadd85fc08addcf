"""The render factory: training and test data made from objects, with exact cameras.

    spec.py             ObjectSpec: what to render (a procedural instance or a mesh file)
    procedural.py       procedural objects the project builds itself (mugs, cars, chairs, ...)
    meshes.py           the shared textured meshes, unpacked and normalised
    objects.py          the catalogue: splits by object and category, `load_object`
    render.py           the headless OpenGL rasteriser (RGB, coverage, depth)
    sequences.py        multi-view sequences with backgrounds and degradations; the cache writer
    correspondences.py  dense ground-truth matches between two rendered views, from depth
    samples.py          the `sample_images/` sets

Readers of user input (photo folders, CO3D, crops, frame sampling) live in `relpose_cli.data`.
"""
