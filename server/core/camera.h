// Cameras in patient space (LPS mm) and the named views of the radiological convention: an
// anterior view looks from the patient's front (-P) towards +P with superior up, so the
// patient's right appears on the image's left; posterior, left, right, superior and inferior
// likewise. The default distance frames the whole volume.
#pragma once

#include <string>

#include "brickstore/core/status.h"
#include "brickstore/core/volume_info.h"
#include "server/core/vec.h"

namespace gvx {

struct Camera {
  double eye[3] = {0, 0, 0};
  double center[3] = {0, 0, 0};
  double up[3] = {0, 0, 1};
  double fov_deg = 30;      // vertical field of view (perspective)
  bool ortho = false;
  double ortho_height = 0;  // mm; 0: frame the volume
  // Near and far planes, perpendicular to the view direction, at these distances (mm) from the
  // eye: only what lies between them is drawn. 0: no plane.
  double near_mm = 0, far_mm = 0;
};

// Whether the camera can make an image: finite vectors (within 1e30 mm), the eye apart from the centre, an up
// vector that is not zero and not along the view direction, a perspective field of view in
// (0, 170) degrees or an orthographic height >= 0 (0: framed). The message says what is wrong.
Status CheckCamera(const Camera& cam);

// World-space centre and radius of the volume's bounding sphere.
void VolumeBounds(const VolumeInfo& info, double center[3], double* radius);

// Named view: anterior, posterior, left, right, superior, inferior. False if unknown.
bool NamedView(const std::string& name, const VolumeInfo& info, Camera* cam);

}  // namespace gvx
