// gvx-vdb-testgen OUT.vdb: writes the known test grids that tests/test_readers*.py check the
// OpenVDB reader against (no Python OpenVDB binding is needed). Grids:
//   "density" (float, background -3): voxel (x, y, z), x in [-4, 5], y in [2, 8], z in [5, 11],
//       is active when (x + 2y + 3z) % 3 == 0, with value 0.25x + 0.5y - 0.125z; transform:
//       voxel size 0.5, then translation (10, -20, 30).
//   "dens64" (double): the same voxels and transform.
//   "labels" (int32): one active voxel (unsupported type).
//   "affine" (float, background 1.5): voxel (x, y, z), x in [-7, -3], y in [-5, -2], z in
//       [-9, -6] (all index bounds negative), is active when (x + y + z) is even, with value
//       x - 2y + 0.5z; of the others, those with (x - y) % 3 == 0 are inactive with value 42
//       (not the background); transform: the affine map with rows (0.6, 0.3, 0, 0),
//       (-0.2, 0.9, 0.1, 0), (0.05, -0.1, 1.7, 0), (-12, 7.5, 101, 1) (OpenVDB's row-vector
//       convention: world = (x, y, z, 1) * M).
//   "tiles" (float, background 0, unit transform): an active 8^3 tile of 2.5 over [8, 15] x
//       [0, 7] x [-8, -1], an inactive 8^3 tile of 7 over [16, 23] x [0, 7] x [-8, -1] and one
//       active voxel of 9 at (24, 7, -1).
//   "big64" (double, background 0, unit transform): active voxels of 1 at (0, 0, 0), 1e300 at
//       (1, 0, 0) and -1e39 at (0, 0, 1), beyond the float32 range.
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

  auto aff = openvdb::FloatGrid::create(1.5f);
  auto aa = aff->getAccessor();
  for (int x = -7; x <= -3; ++x)
    for (int y = -5; y <= -2; ++y)
      for (int z = -9; z <= -6; ++z) {
        if (((x + y + z) % 2 + 2) % 2 == 0)
          aa.setValueOn(openvdb::Coord(x, y, z), float(x - 2 * y + 0.5 * z));
        else if (((x - y) % 3 + 3) % 3 == 0)
          aa.setValueOff(openvdb::Coord(x, y, z), 42.0f);
      }
  const openvdb::math::Mat4d m(0.6, 0.3, 0.0, 0.0, -0.2, 0.9, 0.1, 0.0, 0.05, -0.1, 1.7, 0.0,
                               -12.0, 7.5, 101.0, 1.0);
  aff->setTransform(openvdb::math::Transform::createLinearTransform(m));
  aff->setName("affine");

  auto t = openvdb::FloatGrid::create(0.0f);
  t->tree().addTile(1, openvdb::Coord(8, 0, -8), 2.5f, true);
  t->tree().addTile(1, openvdb::Coord(16, 0, -8), 7.0f, false);
  t->getAccessor().setValueOn(openvdb::Coord(24, 7, -1), 9.0f);
  t->setName("tiles");

  auto big = openvdb::DoubleGrid::create(0.0);
  auto ba = big->getAccessor();
  ba.setValueOn(openvdb::Coord(0, 0, 0), 1.0);
  ba.setValueOn(openvdb::Coord(1, 0, 0), 1e300);
  ba.setValueOn(openvdb::Coord(0, 0, 1), -1e39);
  big->setName("big64");
  openvdb::GridPtrVec grids{f, d, i, aff, t, big};
  openvdb::io::File(argv[1]).write(grids);
  return 0;
}
