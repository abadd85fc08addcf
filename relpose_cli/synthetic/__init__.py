"""The render factory: training and test data made from objects, with exact cameras.

    spec.py             ObjectSpec: what to render (a procedural instance or a mesh file)
    textures.py         procedural colours and textures
    primitives.py       meshes, transforms and materials procedural objects are built from
    procedural.py       procedural objects the project builds itself (mugs, cars, chairs, ...)
    meshes.py           the shared textured meshes, unpacked and normalised
    objects.py          the catalogue: splits by object and category, `load_object`
    render.py           the headless OpenGL rasteriser (RGB, coverage, depth)
    viewpoints.py       cameras of a sequence: turntable band or whole sphere, look-at, roll
    backgrounds.py      plain, gradient, noise and photo backgrounds; the ground shadow
    crops.py            the inference crop of a render and camera-like degradations
    sequences.py        multi-view sequences; the cache writer (`python -m ...sequences`)
    samples.py          the `sample_images/` sets

Readers of user input (photo folders, CO3D, crops, frame sampling) live in `relpose_cli.data`.
"""
