// gvx-vdb-testgen OUT.vdb: writes the known test grids that tests/test_readers*.py check the
// OpenVDB reader against (no Python OpenVDB binding is needed). Grids:
//   "density" (float, background -3): voxel (x, y, z), x in [-4, 5], y in [2, 8], z in [5, 11],
//       is active when (x + 2y + 3z) % 3 == 0, with value 0.25x + 0.5y - 0.125z; transform:
//       voxel size 0.5, then translation (10, -20, 30).
//   "dens64" (double): the same voxels and transform.
//   "labels" (int32): one active voxel (unsupported type).
#include <openvdb/openvdb.h>

#include <cstdio>

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: gvx-vdb-testgen OUT.vdb\n");
    return 2;
  }
  openvdb::initialize();
  auto f = openvdb::FloatGrid::create(-3.0f);
  auto d = openvdb::DoubleGrid::create(-3.0);
  auto xf = openvdb::math::Transform::createLinearTransform(0.5);
  xf->postTranslate(openvdb::Vec3d(10, -20, 30));
  auto fa = f->getAccessor();
  auto da = d->getAccessor();
  for (int x = -4; x <= 5; ++x)
    for (int y = 2; y <= 8; ++y)
      for (int z = 5; z <= 11; ++z)
        if (((x + 2 * y + 3 * z) % 3 + 3) % 3 == 0) {
          double v = 0.25 * x + 0.5 * y - 0.125 * z;
          fa.setValueOn(openvdb::Coord(x, y, z), float(v));
          da.setValueOn(openvdb::Coord(x, y, z), v);
        }
  f->setTransform(xf);
  d->setTransform(xf->copy());
  f->setName("density");
  d->setName("dens64");
  auto i = openvdb::Int32Grid::create(0);
  i->getAccessor().setValueOn(openvdb::Coord(1, 2, 3), 7);
  i->setName("labels");
  openvdb::GridPtrVec grids{f, d, i};
  openvdb::io::File(argv[1]).write(grids);
  return 0;
}
