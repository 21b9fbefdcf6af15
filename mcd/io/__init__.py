"""Input/output: dataset format v1, OpenPose JSON, PROX-style recordings, method results.

Formats are documented in docs/dataset-format.md and docs/results-format.md. Every read
problem raises DatasetFormatError (a ValueError) naming the file, field, expected and found.
"""
from mcd.io.body_params import read_body_params, write_body_params
from mcd.io.dataset import (
    DatasetManifest, read_dataset, read_dataset_manifest, read_sequence, sequence_complete, validate_sequence,
    write_dataset_manifest, write_sequence,
)
from mcd.io.errors import DatasetFormatError
from mcd.io.lazy import LazyFrames
from mcd.io.openpose import (
    OpenPosePerson, read_openpose_json, read_openpose_people, read_openpose_person, validate_keypoints,
    write_openpose_json,
)
from mcd.io.prox import is_prox_recording, read_prox_recording
from mcd.io.results import MethodResult, list_results, read_results, results_complete, write_results
from mcd.io.structures import (
    FORMAT_VERSION, BodyParamsNP, CameraInfo, FrameInputs, GroundTruth, SceneMesh, Sequence,
)
from mcd.io.versions import package_versions

__all__ = [
    "FORMAT_VERSION", "BodyParamsNP", "CameraInfo", "DatasetFormatError", "DatasetManifest", "FrameInputs",
    "GroundTruth", "LazyFrames", "MethodResult", "OpenPosePerson", "SceneMesh", "Sequence", "is_prox_recording",
    "list_results", "package_versions", "read_body_params", "read_dataset", "read_dataset_manifest",
    "read_openpose_json", "read_openpose_people", "read_openpose_person", "read_prox_recording", "read_results",
    "read_sequence", "results_complete", "sequence_complete", "validate_keypoints", "validate_sequence",
    "write_body_params", "write_dataset_manifest", "write_openpose_json", "write_results", "write_sequence",
]
