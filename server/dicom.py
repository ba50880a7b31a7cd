"""A scan's ultrasound cine as a DICOM Ultrasound Multi-frame Image (pydicom).

SOP class 1.2.840.10008.5.1.4.1.1.3.1; 8-bit MONOCHROME2 frames, one per observation, with
the frame time (Cine module) and the probe's physical pixel spacing in the US Region
Calibration module (cm, as DICOM has it: docs/control.md's lateral spacing a across, the imaging depth
over the rows down). Patient and study identifiers come from the subject snapshot (synthetic
subjects: the name is the subject id); dates are UTC, with TimezoneOffsetFromUTC "+0000". The
UIDs derive from the scan id, so that a re-export is the same study, series and instance.
"""

from __future__ import annotations

import io
import uuid

import numpy as np
import pydicom
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import ExplicitVRLittleEndian

from server.db import ScanRow, aware_utc
from ultradp.data.episode import Episode
from ultradp.robot_description import TOOL

US_MULTIFRAME = "1.2.840.10008.5.1.4.1.1.3.1"
FRAME_TIME_MS = 100.0  # Δt = 0.1 s (docs/control.md)


def uid(scan_id: str, what: str) -> str:
    """A UID that is the same at every export of ``scan_id``: 2.25 and a name-based UUID (v5)."""
    return f"2.25.{uuid.uuid5(uuid.NAMESPACE_URL, f'urn:ultradp:{scan_id}:{what}').int}"


def export(row: ScanRow, episode: Episode) -> bytes:
    """The DICOM Part 10 file of the scan's ultrasound cine."""
    frames = np.ascontiguousarray(episode["obs/us"], dtype=np.uint8)
    us = episode.attrs["config"]["scene"]["ultrasound"]
    subject = row.subject or {}
    when = aware_utc(row.started_at or row.created_at)  # UTC
    ds = Dataset()
    ds.file_meta = FileMetaDataset()
    ds.file_meta.MediaStorageSOPClassUID = US_MULTIFRAME
    ds.file_meta.MediaStorageSOPInstanceUID = uid(row.id, "instance")
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.file_meta.ImplementationClassUID = uid("ultradp", "implementation")

    ds.SpecificCharacterSet = "ISO_IR 192"
    ds.SOPClassUID, ds.SOPInstanceUID = US_MULTIFRAME, ds.file_meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID, ds.SeriesInstanceUID = uid(row.id, "study"), uid(row.id, "series")
    ds.FrameOfReferenceUID, ds.PositionReferenceIndicator = uid(row.id, "frame of reference"), ""
    ds.TimezoneOffsetFromUTC = "+0000"
    date, time = when.strftime("%Y%m%d"), when.strftime("%H%M%S.%f")
    ds.StudyDate = ds.SeriesDate = ds.ContentDate = ds.AcquisitionDate = date
    ds.StudyTime = ds.SeriesTime = ds.ContentTime = ds.AcquisitionTime = time
    ds.AccessionNumber, ds.ReferringPhysicianName = "", ""
    ds.StudyID = row.id[:16]
    ds.StudyDescription = "Robotic carotid ultrasound (simulated)"
    ds.SeriesDescription = f"UltraDP scan {row.id}"[:64]
    ds.Modality, ds.SeriesNumber, ds.InstanceNumber = "US", 1, 1
    ds.Manufacturer, ds.ManufacturerModelName = "UltraDP", "simulated linear probe"
    ds.SoftwareVersions = row.software_version or ""
    ds.PatientName = f"Subject^{subject.get('id', row.subject_id)}"
    ds.PatientID = str(subject.get("id", row.subject_id))[:64]
    ds.PatientBirthDate = ""
    ds.PatientSex = {"female": "F", "male": "M"}.get(subject.get("sex"), "O")
    if subject.get("age_years") is not None:
        ds.PatientAge = f"{int(subject['age_years']):03d}Y"
    ds.BodyPartExamined = "NECK"
    ds.PatientOrientation = ""
    ds.ImageType = ["ORIGINAL", "PRIMARY", "VASCULAR", "0001"]  # B-mode (value 4: tissue, 2D)
    ds.LossyImageCompression = "00"

    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.NumberOfFrames, (ds.Rows, ds.Columns) = len(frames), frames.shape[1:]
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 8, 8, 7, 0
    ds.FrameTime = FRAME_TIME_MS
    ds.FrameIncrementPointer = pydicom.tag.Tag("FrameTime")
    ds.CineRate, ds.RecommendedDisplayFrameRate = 10, 10
    ds.SequenceOfUltrasoundRegions = [
        _region(ds.Columns, ds.Rows, TOOL.face_length_m / ds.Columns, us["depth_m"] / ds.Rows, us["frequency_mhz"])
    ]
    ds.PixelData = frames.tobytes()
    out = io.BytesIO()
    ds.save_as(out, enforce_file_format=True)
    return out.getvalue()


def _region(columns: int, rows: int, dx_m: float, dy_m: float, frequency_mhz: float) -> Dataset:
    """The US Region Calibration item of the whole B-mode image (cm per pixel)."""
    region = Dataset()
    region.RegionSpatialFormat = 1  # 2D
    region.RegionDataType = 1  # tissue
    region.RegionFlags = 0
    region.RegionLocationMinX0, region.RegionLocationMinY0 = 0, 0
    region.RegionLocationMaxX1, region.RegionLocationMaxY1 = columns - 1, rows - 1
    region.PhysicalUnitsXDirection = region.PhysicalUnitsYDirection = 3  # cm
    region.PhysicalDeltaX, region.PhysicalDeltaY = dx_m * 100.0, dy_m * 100.0
    region.ReferencePixelX0, region.ReferencePixelY0 = columns // 2, 0  # the middle of the transducer face
    region.ReferencePixelPhysicalValueX = region.ReferencePixelPhysicalValueY = 0.0
    region.TransducerFrequency = int(round(frequency_mhz * 1000))  # kHz
    return region
