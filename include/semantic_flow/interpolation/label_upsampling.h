#pragma once
// Upsampling a flow field computed at a reduced processing scale back to the input resolution
// without mixing segments: each output pixel interpolates only the low-resolution pixels of its
// own label (background or one object instance, at the input resolution).
//
// Why: the pipeline solves the background and every object separately at the processing scale
// and stitches them; a plain bilinear resize then blends an object's flow with the background's
// across a band along every mask boundary, and the nearest-neighbour low-resolution mask puts
// that boundary up to a processing pixel off the input mask. At half scale that band held 1.9 %
// of the objects' ground-truth pixels at Fl 66 % on the validation scenes.
#include <opencv2/core.hpp>

#include "semantic_flow/flow_field.h"

namespace semantic_flow {

// Gives every invalid pixel of `field` the flow of its nearest valid pixel (Euclidean,
// cv::distanceTransform's label mode) and leaves `valid` as it is. Why: both upsamplings below
// interpolate the 2x2 low-resolution neighbours, so a valid pixel next to a hole would otherwise
// take in the hole's meaningless value (0 in the pipeline). Returns the number of pixels
// changed; a field with no valid pixel is left as it is. Throws Error on a type / size mismatch.
int spreadIntoHoles(FlowField& field);

struct LabelUpsampled {
  cv::Mat flow;  // CV_32FC2 at the output size, in the input's (low-resolution) pixel units
  // CV_32SC2 at the output size: (x, y) of the low-resolution pixel each output pixel takes its
  // per-pixel attributes from (flow source, instance): the nearest one of its own label.
  cv::Mat from;
  int by_label = 0;   // output pixels interpolated from their own label's 2x2 neighbours
  int by_search = 0;  // ... from the nearest pixel of their label within the search radius
  int unmatched = 0;  // ... no pixel of their label nearby: plain bilinear, nearest attributes
};

// flow_low: CV_32FC2; labels_low: CV_16U of the same size (the label each flow pixel belongs
// to); labels_high: CV_16U at the output size. Sample positions follow cv::resize's
// INTER_LINEAR (x_low = (x + 0.5) * w_low / w_high - 0.5). An output pixel whose 2x2
// neighbours hold none of its label takes the nearest low-resolution pixel of that label
// within search_radius (Chebyshev, low-resolution pixels); failing that, the plain bilinear
// value. Throws Error on empty inputs or type / size mismatches.
LabelUpsampled upsampleWithinLabels(const cv::Mat& flow_low, const cv::Mat& labels_low,
                                    const cv::Mat& labels_high, int search_radius = 2);

}  // namespace semantic_flow
