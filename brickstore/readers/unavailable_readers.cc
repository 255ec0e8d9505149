// Fallbacks for readers whose library this build lacks: each says which option enables it.
#include "brickstore/readers/input.h"

namespace gvx {
#ifndef GVX_HAVE_VTK
Status OpenNifti(const std::string& p, const InputOptions&, std::unique_ptr<SlabSource>*) {
  return Status::Error(p + ": NIfTI needs GVX built with VTK (-DGVX_WITH_VTK=ON)");
}
Status OpenNrrd(const std::string& p, const InputOptions&, std::unique_ptr<SlabSource>*) {
  return Status::Error(p + ": NRRD needs GVX built with VTK (-DGVX_WITH_VTK=ON)");
}
Status OpenMetaImage(const std::string& p, const InputOptions&, std::unique_ptr<SlabSource>*) {
  return Status::Error(p + ": MetaImage needs GVX built with VTK (-DGVX_WITH_VTK=ON)");
}
Status OpenDicomFolder(const std::string& p, const InputOptions&, std::unique_ptr<SlabSource>*) {
  return Status::Error(p + ": DICOM needs GVX built with VTK and vtk-dicom (-DGVX_WITH_VTK=ON)");
}
std::string DetachedDataFile(const std::string&, bool) { return ""; }  // nothing reads them here
#endif
#ifndef GVX_HAVE_OPENVDB
Status OpenVdb(const std::string& p, const InputOptions&, std::unique_ptr<SlabSource>*) {
  return Status::Error(p + ": OpenVDB input needs GVX built with OpenVDB (-DGVX_WITH_OPENVDB=ON)");
}
#endif
}  // namespace gvx
