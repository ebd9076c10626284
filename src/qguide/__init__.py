"""qguide: RGB-guided adaptive depth sampling.

An implementation of Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?" (CVPR 2022):
Q maps (the per-pixel expected error of a predictor under random sampling, Eq. 5 and
Algorithm 1), an RGB-to-Q translation network (Step 3), Gaussian sampling with a coarse grid
(Step 4, Eqs. 6-7) and the reconstruction networks and evaluation that compare it with random,
grid and superpixel patterns.
"""

__version__ = "0.1.0"

from qguide.core.errors import QGuideError  # noqa: E402

__all__ = ["QGuideError", "Sampler", "__version__"]


def __getattr__(name):  # ``from qguide import Sampler`` without importing torch at ``import qguide``
    if name == "Sampler":
        from qguide.sensor.sampler import Sampler

        return Sampler
    raise AttributeError(f"module 'qguide' has no attribute {name!r}")


# Old module paths (before the grouped layout of issue 28) keep working for one release, with a warning.
_MOVED = {
    'qguide._io': 'qguide.core.atomic',
    'qguide._settings': 'qguide.core.settings',
    'qguide._defaults': 'qguide.core.defaults',
    'qguide.checkpoint': 'qguide.core.checkpoint',
    'qguide.config': 'qguide.core.config',
    'qguide.distributed': 'qguide.core.distributed',
    'qguide.errors': 'qguide.core.errors',
    'qguide.naming': 'qguide.core.naming',
    'qguide.parallel': 'qguide.core.parallel',
    'qguide.seeding': 'qguide.core.seeding',
    'qguide.store': 'qguide.core.store',
    'qguide.cli_checks': 'qguide.cli.argtypes',
    'qguide.cli_settings': 'qguide.cli.setting_flags',
    'qguide.cli_data': 'qguide.cli.data_commands',
    'qguide.cli_patterns': 'qguide.cli.pattern_commands',
    'qguide.cli_sample': 'qguide.cli.sensor_commands',
    'qguide.cli_train': 'qguide.cli.train_commands',
    'qguide.sampler': 'qguide.sensor.sampler',
    'qguide.sampler_density': 'qguide.sensor.density',
    'qguide.sampler_inputs': 'qguide.sensor.inputs',
    'qguide.sampler_online': 'qguide.sensor.online',
    'qguide.sampler_spec': 'qguide.sensor.spec',
    'qguide.selfcheck': 'qguide.sensor.selfcheck',
    'qguide.sensor_files': 'qguide.sensor.files',
    'qguide.simulate': 'qguide.sensor.simulate',
    'qguide.onnx_backend': 'qguide.sensor.onnx_backend',
    'qguide.export': 'qguide.sensor.onnx_export',
    'qguide.verify': 'qguide.sensor.verify',
    'qguide.models': 'qguide.sensor.models',
    'qguide.figures': 'qguide.evaluate.figures',
    'qguide.report': 'qguide.evaluate.report',
    'qguide.gofer': 'qguide.patterns.gofer',
    'qguide.patterns.export': 'qguide.patterns.pattern_files',
    'qguide.pipeline.data': 'qguide.pipeline.data_stages',
    'qguide.pipeline.qmaps': 'qguide.pipeline.qmap_stage',
    'qguide.pipeline.rgb2q': 'qguide.pipeline.rgb2q_stages',
    'qguide.pipeline.recon': 'qguide.pipeline.recon_stages',
    'qguide.pipeline.sampling': 'qguide.pipeline.sampling_stages',
    'qguide.pipeline.evaluation': 'qguide.pipeline.evaluation_stages',
    'qguide.pipeline.gofer': 'qguide.pipeline.gofer_stage',
    'qguide.training.settings': 'qguide.training.recipes',
    'qguide.data.folder': 'qguide.data.formats.folder',
    'qguide.data.formats.base': 'qguide.data.formats.dataset_format',
}


class _MovedModuleFinder:
    """Resolve ``qguide.<old name>`` to its new module, with a :class:`DeprecationWarning`."""

    @classmethod
    def find_spec(cls, fullname, path=None, target=None):
        new = _MOVED.get(fullname)
        if new is None:
            return None
        import importlib.util

        return importlib.util.spec_from_loader(fullname, _MovedModuleLoader(new))


class _MovedModuleLoader:
    def __init__(self, new):
        self.new = new

    def create_module(self, spec):
        import importlib
        import warnings

        warnings.warn(f"{spec.name} moved to {self.new}; the old name goes in the next release",
                      DeprecationWarning, stacklevel=3)
        module = importlib.import_module(self.new)
        self._spec = module.__spec__
        return module

    def exec_module(self, module):
        # importlib has just set the old name's spec on the module: give it back its own, or the
        # new module would stop being a package (importlib.resources.files of it fails)
        module.__spec__ = self._spec


import sys as _sys  # noqa: E402

_sys.meta_path.append(_MovedModuleFinder)
