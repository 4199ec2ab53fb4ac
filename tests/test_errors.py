"""One base class for hew's user-facing errors: ``except HewError`` catches every one of them,
and each keeps its standard base so ``except ValueError`` / ``except RuntimeError`` still work."""

import importlib

import pytest

from hew.errors import HewError

USER_ERRORS = [
    ("hew.mesh.validate", "MeshError", ValueError),
    ("hew.mesh.io", "ExportError", ValueError),
    ("hew.mesh.quality", "MetricsInputError", ValueError),
    ("hew.animate", "AnimateError", ValueError),
    ("hew.fit.align", "FitError", ValueError),
    ("hew.objectives.reference", "LossInputError", ValueError),
    ("hew.batch", "BatchError", ValueError),
    ("hew.render.cameras", "CameraError", ValueError),
    ("hew.render.ops", "RenderInputError", ValueError),
    ("hew.templates.base", "TemplateError", ValueError),
    ("hew.templates.flame", "UnsafePickleError", ValueError),
    ("hew.generate.config", "GenerateError", ValueError),
    ("hew.generate.config", "NonFiniteLossError", RuntimeError),
    ("hew.landmarks.detect", "LandmarkError", ValueError),
    ("hew.landmarks.detect", "NoFaceFound", ValueError),
    ("hew.view", "ViewError", ValueError),
    ("hew.run.outputs", "OutputError", ValueError),
    ("hew.guidance.weights", "GuidanceUnavailable", RuntimeError),
    ("hew.guidance.sds", "GuidanceInputError", ValueError),
    ("hew.guidance.clip", "ClipWeightsUnavailable", ValueError),
    ("hew.guidance.condition", "ConditionInputError", ValueError),
    ("hew.bench.config", "BenchError", ValueError),
    ("hew.components", "SettingsError", ValueError),
]


@pytest.mark.parametrize("module, name, standard", USER_ERRORS)
def test_user_errors_derive_from_hew_error_and_keep_their_base(module, name, standard):
    cls = getattr(importlib.import_module(module), name)
    assert issubclass(cls, HewError) and issubclass(cls, standard)


def test_bad_input_is_caught_as_hew_error_and_as_value_error(rng):
    from hew.mesh.validate import validate_mesh

    vertices = rng.normal(size=(4, 3))
    faces = [[0, 1, 7]]  # vertex 7 does not exist
    with pytest.raises(HewError, match="outside 0..3"):
        validate_mesh(vertices, faces)
    with pytest.raises(ValueError):
        validate_mesh(vertices, faces)
