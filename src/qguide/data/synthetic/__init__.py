"""A SYNTHIA-like synthetic urban driving RGB-D generator (the embedded default dataset).

Every frame is a street seen from a car: a pinhole camera at about 1.5 m looks down a straight
street with a road (lane markings, zebra crossings), kerbs, sidewalks, building rows with windows
and painted bands, gaps revealing a second row of buildings, a cross street and a far row of
buildings and towers at the end of the street (up to ~250 m, beyond the usual 100 m depth
threshold), parked and moving cars, street lights, signs and trees, under a sky with clouds.

The image is produced by vectorised ray casting with NumPy: one ray per pixel centre is
intersected with every analytic primitive (horizontal planes, axis-aligned boxes, capped
cylinders, noise-eroded spheres), each restricted to the screen rectangle its bounding box
projects to, and the nearest hit wins (z-buffer). Colour comes from procedural, box-filtered
textures in world coordinates, Lambertian sun light with ray-cast shadows, ambient light with
contact occlusion, and distance haze. Depth is the z distance along the optical axis in metres
(like SYNTHIA and KITTI); sky pixels have no return and hold 0.

The layout depends only on the seed, and the focal length is proportional to the image width,
so a frame at twice the size is the same scene at higher detail.

The generator is split by scene part: :mod:`~qguide.data.synthetic.noise` (procedural noise),
:mod:`~qguide.data.synthetic.primitives` (geometry and ray intersections),
:mod:`~qguide.data.synthetic.street` (the layout: road, camera, light, buildings),
:mod:`~qguide.data.synthetic.street_objects` (lamps, signs, trees, cars),
:mod:`~qguide.data.synthetic.materials` (textures and colours),
:mod:`~qguide.data.synthetic.raycast` (visibility, lighting, shadows, haze, sky),
:mod:`~qguide.data.synthetic.generator` (:func:`synthesize_frame`),
:mod:`~qguide.data.synthetic.writer` (:func:`write_synthetic_dataset`, :func:`render_preview`) and
:mod:`~qguide.data.synthetic.options` (:class:`SyntheticOptions`, the options of its ``data.sources`` item).
"""

from qguide.data.synthetic.generator import SEED_STRIDE, synthesize_frame, synthesize_split_names
from qguide.data.synthetic.options import SyntheticOptions, synthetic_options
from qguide.data.synthetic.primitives import FOCAL_PER_WIDTH
from qguide.data.synthetic.writer import render_preview, write_synthetic_dataset

__all__ = [
    "FOCAL_PER_WIDTH",
    "SEED_STRIDE",
    "SyntheticOptions",
    "render_preview",
    "synthesize_frame",
    "synthesize_split_names",
    "synthetic_options",
    "write_synthetic_dataset",
]
