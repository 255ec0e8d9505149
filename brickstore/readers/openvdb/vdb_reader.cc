// OpenVDB reader: one float or double grid of a .vdb file becomes a dense float32 volume over the
// grid's active-voxel bounding box; each voxel reads as the tree's value there (copyToDense): an
// inactive voxel or tile as the value it holds, untouched space as the background. double grids
// are converted to float32, which is not lossless (documented; no store type holds doubles), and
// a value beyond the float32 range is an error.
//
// Geometry: VDB world space is taken as LPS millimetres. Store voxel (i, j, k) is VDB index
// coordinate bbox.min + (i, j, k) (VDB index coordinates name voxel centres, as DICOM and NIfTI
// indices do), so the patient matrix is the grid's linear index-to-world transform, shifted to
// bbox.min. Non-linear (frustum) transforms are refused.
//
// Memory: OpenVDB loads the (sparse) tree whole; the dense volume is produced a slab at a time
// with tools::copyToDense over the slab's bounding box. Not thread-safe (one driver thread).
#include <openvdb/io/File.h>
#include <openvdb/openvdb.h>
#include <openvdb/tools/Dense.h>

#include <cmath>
#include <cstdio>
#include <string>
#include <vector>

#include "brickstore/readers/input.h"

namespace gvx {
namespace {

class VdbSource : public SlabSource {
 public:
  const VolumeInfo& info() const override { return info_; }
  Status ReadSlices(uint32_t z0, uint32_t count, void* dst) override {
    try {
      const openvdb::Coord lo = bbox_.min();
      openvdb::CoordBBox slab(openvdb::Coord(lo.x(), lo.y(), lo.z() + int(z0)),
                              openvdb::Coord(bbox_.max().x(), bbox_.max().y(),
                                             lo.z() + int(z0 + count) - 1));
      if (float_grid_) {
        openvdb::tools::Dense<float, openvdb::tools::LayoutXYZ> dense(slab,
                                                                      static_cast<float*>(dst));
        openvdb::tools::copyToDense(*float_grid_, dense);
        return Status::Ok();
      }
      // A double grid goes through a double slice, so that a value beyond float32 is named
      // (converting it to float is undefined behaviour) as the other readers name it.
      const size_t slice_voxels = size_t(info_.dims[0]) * info_.dims[1];
      scratch_.resize(slice_voxels);
      for (uint32_t i = 0; i < count; ++i) {
        const int z = lo.z() + int(z0 + i);
        openvdb::CoordBBox one(openvdb::Coord(lo.x(), lo.y(), z),
                               openvdb::Coord(bbox_.max().x(), bbox_.max().y(), z));
        openvdb::tools::Dense<double, openvdb::tools::LayoutXYZ> dense(one, scratch_.data());
        openvdb::tools::copyToDense(*double_grid_, dense);
        float* out = static_cast<float*>(dst) + i * slice_voxels;
        for (size_t v = 0; v < slice_voxels; ++v) {
          const double d = scratch_[v];
          // From 2^128 - 2^103 on (half an ulp past FLT_MAX) a double rounds to infinity.
          if (std::fabs(d) >= 0x1.ffffffp+127 && std::isfinite(d)) {
            char b[32];
            std::snprintf(b, sizeof b, "%.6g", d);
            return Status::Error(path_ + ": value " + b + " at slice " + std::to_string(z0 + i) +
                                 " of grid '" + grid_name_ +
                                 "' overflows float32, the store's type for double grids "
                                 "(|value| <= 3.4e+38)");
          }
          out[v] = float(d);  // NaN and infinities stay so; the pre-filter refuses them
        }
      }
    } catch (const std::exception& e) {
      return Status::Error(path_ + ": reading grid '" + grid_name_ + "': " + e.what());
    }
    return Status::Ok();
  }

  std::string path_, grid_name_;
  openvdb::FloatGrid::Ptr float_grid_;
  openvdb::DoubleGrid::Ptr double_grid_;
  openvdb::CoordBBox bbox_;
  VolumeInfo info_;
  std::vector<double> scratch_;  // one slice of a double grid
};

}  // namespace

Status OpenVdb(const std::string& path, const InputOptions& opt, std::unique_ptr<SlabSource>* out) {
  openvdb::initialize();
  std::unique_ptr<VdbSource> src(new VdbSource());
  src->path_ = path;
  openvdb::GridBase::Ptr base;
  try {
    openvdb::io::File file(path);
    file.open(false);
    std::string names;
    std::string want = opt.vdb_grid;
    for (auto it = file.beginName(); it != file.endName(); ++it) {
      names += (names.empty() ? "" : ", ") + std::string("'") + *it + "'";
    }
    if (want.empty()) {
      // The first float or double grid by name (io::File keeps its grids in a map by name, not
      // in file order), by metadata only (nothing loaded yet).
      openvdb::GridPtrVecPtr metas = file.readAllGridMetadata();
      for (const auto& g : *metas) {
        if (g->isType<openvdb::FloatGrid>() || g->isType<openvdb::DoubleGrid>()) {
          want = g->getName();
          break;
        }
      }
      if (want.empty())
        return Status::Error(path + ": unsupported data type: no float or double grid (grids: " +
                             names + ")");
    } else if (!file.hasGrid(want)) {
      return Status::Error(path + ": no grid named '" + want + "' (grids: " + names + ")");
    }
    base = file.readGrid(want);
    file.close();
    src->grid_name_ = want;
  } catch (const std::exception& e) {
    return Status::Error(path + ": cannot read the OpenVDB file (truncated or damaged?): " + e.what());
  }
  if (base->isType<openvdb::FloatGrid>()) src->float_grid_ = openvdb::gridPtrCast<openvdb::FloatGrid>(base);
  else if (base->isType<openvdb::DoubleGrid>()) src->double_grid_ = openvdb::gridPtrCast<openvdb::DoubleGrid>(base);
  else
    return Status::Error(path + ": unsupported data type: grid '" + src->grid_name_ + "' holds " +
                         base->valueType() + " (only float and double grids are supported)");
  src->bbox_ = base->evalActiveVoxelBoundingBox();
  if (src->bbox_.empty()) return Status::Error(path + ": grid '" + src->grid_name_ + "' has no active voxels");
  const openvdb::Coord ext = src->bbox_.dim();
  for (int a = 0; a < 3; ++a)
    if (ext[a] <= 0 || ext[a] > (1 << 20))
      return Status::Error(path + ": grid '" + src->grid_name_ + "' bounding box is too large");
  const openvdb::math::Transform& xf = base->transform();
  if (!xf.isLinear())
    return Status::Error(path + ": grid '" + src->grid_name_ +
                         "' has a non-linear transform (frustum); only linear transforms map to a "
                         "patient matrix");
  VolumeInfo& info = src->info_;
  for (int a = 0; a < 3; ++a) info.dims[a] = uint32_t(ext[a]);
  info.dtype = DType::kFloat32;
  const openvdb::Vec3d o = xf.indexToWorld(src->bbox_.min().asVec3d());
  for (int a = 0; a < 3; ++a) {
    openvdb::Vec3d e = src->bbox_.min().asVec3d();
    e[a] += 1.0;
    const openvdb::Vec3d col = xf.indexToWorld(e) - o;
    for (int r = 0; r < 3; ++r) info.patient_matrix[r * 4 + a] = col[r];
  }
  for (int r = 0; r < 3; ++r) info.patient_matrix[r * 4 + 3] = o[r];
  info.source_format = "openvdb";
  info.description = src->grid_name_;
  *out = std::move(src);
  return Status::Ok();
}

}  // namespace gvx
