#pragma once
// A shape prior for a rigid vehicle's dense vz-ratios (not in the paper).
//
// Along a ray, a convex body is entered where the ray crosses the last of its front-facing
// face planes, so over the body's image its inverse depth 1/Z is the minimum of the faces'
// (each affine in the image): a concave function. A rigid object's vz-ratio omega = v_z / Z
// (sgm/object_flow.h; for an epipole at infinity its disparity) is 1/Z times one constant, so
// it is concave too when v_z > 0 and convex when v_z < 0. A vehicle is not convex as a whole
// (the bonnet and the cabin form a concave crease), but its horizontal sections are (box-like
// body, box-like cabin), and an image row is a near-horizontal section.
//
// What breaks the prior is what the matcher gets wrong on a vehicle: a window that mirrors the
// far street (or shows it through the glass) matches as a surface much farther away than the
// body around it, a valley in omega that no convex body has. Raising each row of an object to
// its upper hull (the smallest row-wise concave function not below omega) bridges such a valley
// with the straight line between the body on either side; a row without a valley is unchanged.
// Columns are not treated: vertical sections cross the bonnet-cabin crease.
//
// Validation (sf_run --scale 0.5, Fl-fg occ; sf_scenes seed 2002 24 pairs / seed 3003 12
// pairs; every object with planes): without 18.24 / 23.15 %, rows 17.50 / 20.52 %, rows and
// columns 22.85 / 23.42 %, columns only 19.46 / 23.78 %; the rows with each row's values clipped
// at their 95 / 90 / 85 / 75 % quantile before the hull (fewer single-superpixel spikes bridged)
// 16.72 / 21.42, 16.66 / 21.52, 16.91 / 22.16, 16.59 / 22.40 (the near end of a close van is its
// row's largest values); the first and last 5 px of each run left out (SGM spreads an occluder's
// flow into the object behind it) 17.24 / 20.52, but the 1242x375 test drive 18.52 -> 23.80.
// Which objects get it: PipelineOptions::object_row_envelope.
#include <opencv2/core.hpp>

namespace semantic_flow {

// omega: CV_32F, NaN where unknown. mask: CV_8U of the same size, != 0 on the object. Each
// maximal run of consecutive mask pixels with finite omega in a row is raised to the upper hull
// of sign * omega (sign = +1 when larger omega is nearer, -1 otherwise: the lower hull of
// omega). NaN pixels and mask gaps split runs (an occluder in front of the object), and runs of
// fewer than 3 pixels are left as they are. Throws Error on size or type mismatches.
void raiseRowsToEnvelope(cv::Mat& omega, const cv::Mat& mask, double sign);

}  // namespace semantic_flow
