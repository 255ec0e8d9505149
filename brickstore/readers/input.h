// Opening an input scan for the pre-filter: picks the reader by what INPUT is (a folder: DICOM;
// .nii/.nii.gz: NIfTI; .nrrd/.nhdr: NRRD; .mha/.mhd: MetaImage; .vdb: OpenVDB; anything else:
// raw with its JSON sidecar INPUT.json) and returns a SlabSource. Readers built without their
// library report that clearly. Each reader lives in its own file and registers in input.cc.
#pragma once

#include <memory>
#include <string>

#include "brickstore/core/slab_source.h"
#include "brickstore/core/status.h"

namespace gvx {

struct InputOptions {
  bool keep_phi = false;  // keep patient name/ID in the store's metadata
  std::string vdb_grid;   // OpenVDB: grid name (default: the float or double grid first by name)
  std::string dicom_series;  // DICOM: SeriesNumber to take when a folder holds several
};

Status OpenInput(const std::string& path, const InputOptions& opt,
                 std::unique_ptr<SlabSource>* out);

// Ok unless `output` exists and is one of the files that OpenInput(input) reads or may read,
// under any spelling, hard link or symbolic link: the input itself; a raw file's sidecar (either
// spelling); a NRRD or MetaImage header's detached data file; for DICOM (a folder, or a .dcm
// file), any file of that folder or below it (a DICOMDIR may name files in subfolders).
// Otherwise an error naming both, for a tool to refuse before it starts: a rename over any of
// them would replace the patient's scan. Reads headers and a folder listing only.
Status CheckOutputIsNotInput(const std::string& input, const std::string& output);

// The individual readers (each returns a clear error when its library is not built in).
Status OpenRawWithSidecar(const std::string& path, std::unique_ptr<SlabSource>* out);
Status OpenNifti(const std::string& path, const InputOptions& opt, std::unique_ptr<SlabSource>* out);
Status OpenNrrd(const std::string& path, const InputOptions& opt, std::unique_ptr<SlabSource>* out);
Status OpenMetaImage(const std::string& path, const InputOptions& opt,
                     std::unique_ptr<SlabSource>* out);
Status OpenDicomFolder(const std::string& path, const InputOptions& opt,
                       std::unique_ptr<SlabSource>* out);
Status OpenVdb(const std::string& path, const InputOptions& opt, std::unique_ptr<SlabSource>* out);

// The detached voxel data file that a NRRD (nrrd = true) or MetaImage header names, as its
// reader resolves it (relative to the header's folder); "" where the voxels are in the header's
// own file, the header cannot be read, or this build has no such reader.
std::string DetachedDataFile(const std::string& header, bool nrrd);

}  // namespace gvx
