#include <gtest/gtest.h>

#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/eval/flow_metrics.h"
#include "semantic_flow/pipeline/flow_pipeline.h"
#include "semantic_flow/synthetic/scene_generator.h"

namespace sf = semantic_flow;

namespace {

sf::PipelineOptions censusOptions() {
  sf::PipelineOptions o;
  o.descriptor = sf::Descriptor::kCensus;  // no model file needed
  return o;
}

sf::FramePair toInput(const sf::SyntheticPair& p) {
  sf::FramePair in;
  in.image1 = p.image1;
  in.image2 = p.image2;
  in.instances1 = p.instance;
  in.K = p.K;
  in.intrinsics_known = true;
  return in;
}

}  // namespace

TEST(FlowPipeline, BeatsZeroFlowByFarOnASyntheticDrive) {
  const sf::SyntheticPair p = sf::generatePair(5, 0, cv::Size(414, 125));
  sf::FlowPipeline pipeline(censusOptions());
  const sf::PipelineResult r = pipeline.process(toInput(p));
  ASSERT_EQ(r.flow.size(), p.image1.size());
  EXPECT_EQ(cv::countNonZero(r.flow.valid), p.image1.size().area());  // dense
  const sf::FlowErrorSummary ours = sf::evaluateFlow(p.flow_occ, r.flow, p.obj_map);
  const sf::FlowField zero =
      sf::FlowField::dense(cv::Mat(p.image1.size(), CV_32FC2, cv::Scalar(0, 0)));
  const sf::FlowErrorSummary none = sf::evaluateFlow(p.flow_occ, zero, p.obj_map);
  EXPECT_LT(ours.all.fl(), 0.5 * none.all.fl())
      << "ours " << ours.all.fl() << " zero " << none.all.fl();
  // Reports: background first, then every instance of frame 1.
  ASSERT_GE(r.objects.size(), 1u);
  EXPECT_EQ(r.objects[0].instance_id, 0);
  EXPECT_EQ(r.objects.size(), 1 + p.objects.size());
  EXPECT_EQ(r.confidence.size(), p.image1.size());
  EXPECT_GT(r.seconds.total, 0.0);
  // Each pixel's source: the instance whose mask it lies in (no erosion here), else the
  // background; every object pixel's flow came from an object stage.
  ASSERT_EQ(r.source_instance.type(), CV_16U);
  ASSERT_EQ(r.source_instance.size(), p.image1.size());
  cv::Mat ids;
  p.instance.convertTo(ids, CV_16U);
  EXPECT_EQ(cv::norm(r.source_instance, ids, cv::NORM_INF), 0.0);
  ASSERT_GT(cv::countNonZero(ids), 0);
  const cv::Mat object_stage = (r.source == static_cast<uchar>(sf::FlowSource::kObjectMatched)) |
                               (r.source == static_cast<uchar>(sf::FlowSource::kObjectFallback)) |
                               (r.source == static_cast<uchar>(sf::FlowSource::kInterpolated));
  EXPECT_EQ(cv::countNonZero((ids != 0) & ~object_stage), 0);
}

TEST(FlowPipeline, BelowFullScaleEachPixelKeepsItsOwnObjectsFlow) {
  // At half scale the flow returns to the input size within each input mask
  // (upsample_within_labels): every pixel's source instance is its own, where a plain bilinear
  // resize takes the nearest processed pixel's and blends across the masks' edges.
  const sf::SyntheticPair p = sf::generatePair(5, 0, cv::Size(414, 125));
  cv::Mat ids;
  p.instance.convertTo(ids, CV_16U);
  sf::PipelineOptions o = censusOptions();
  o.processing_scale = 0.5;
  const sf::PipelineResult within = sf::FlowPipeline(o).process(toInput(p));
  o.upsample_within_labels = false;
  const sf::PipelineResult plain = sf::FlowPipeline(o).process(toInput(p));
  ASSERT_EQ(within.flow.size(), p.image1.size());
  EXPECT_EQ(cv::countNonZero(within.flow.valid), p.image1.size().area());
  const int own = cv::countNonZero(within.source_instance == ids);
  const int own_plain = cv::countNonZero(plain.source_instance == ids);
  EXPECT_GT(own, own_plain);
  EXPECT_GE(own, 0.999 * p.image1.size().area()) << own << " of " << p.image1.size().area();
  // The same processed flow: away from the masks' edges the two agree.
  cv::Mat edges;
  cv::morphologyEx(ids, edges, cv::MORPH_GRADIENT, cv::Mat::ones(7, 7, CV_8U));
  const cv::Mat inner = edges == 0;
  cv::Mat diff;
  cv::absdiff(within.flow.flow, plain.flow.flow, diff);
  double worst = 0;
  cv::minMaxLoc(diff.reshape(1), nullptr, &worst, nullptr, nullptr, cv::Mat());
  EXPECT_GT(worst, 0.0);
  cv::Mat diff_inner;
  diff.copyTo(diff_inner, inner);
  cv::minMaxLoc(diff_inner.reshape(1), nullptr, &worst);
  EXPECT_LT(worst, 1e-4);
}

TEST(FlowPipeline, StreamingGivesTheSameFlowAsPairs) {
  const sf::SyntheticPair p = sf::generatePair(6, 0, cv::Size(320, 96));
  sf::FlowPipeline streaming(censusOptions()), pairwise(censusOptions());
  EXPECT_FALSE(streaming.push(p.image1, p.instance, p.K, true).has_value());  // first frame
  const auto r1 = streaming.push(p.image2, cv::Mat(), p.K, true);
  ASSERT_TRUE(r1.has_value());
  const sf::PipelineResult r2 = pairwise.process(toInput(p));
  EXPECT_EQ(cv::norm(r1->flow.flow, r2.flow.flow, cv::NORM_INF), 0.0);
  // A size change restarts the stream.
  cv::Mat small;
  cv::resize(p.image1, small, cv::Size(160, 48));
  EXPECT_FALSE(streaming.push(small, cv::Mat(), p.K, true).has_value());
}

// Three frames of a drive with objects and the scale-adaptive object costs: the second pair
// reuses the middle frame's features and its shrunk copies (computed while it was the second
// frame of the first pair) and must give what a fresh pipeline gives for that pair.
TEST(FlowPipeline, StreamingReusesAFramesShrunkFeaturesExactly) {
  const sf::DriveSequence drive(11, 3, cv::Size(320, 96));
  sf::PipelineOptions o = censusOptions();
  ASSERT_FALSE(o.object_scales.empty());
  sf::FlowPipeline streaming(o), pairwise(o);
  std::optional<sf::PipelineResult> last;
  for (int i = 0; i < 3; ++i) {
    const sf::SyntheticFrame f = drive.frame(i);
    last = streaming.push(f.image, f.instance, drive.K(), true);
  }
  ASSERT_TRUE(last.has_value());
  const sf::SyntheticPair p = drive.pair(1);
  ASSERT_GT(p.objects.size(), 0u);
  const sf::PipelineResult fresh = pairwise.process(toInput(p));
  EXPECT_EQ(cv::norm(last->flow.flow, fresh.flow.flow, cv::NORM_INF), 0.0);
  EXPECT_EQ(last->objects.size(), fresh.objects.size());
}

// A frame's SIFT is found with the frame; when the SIFT settings change in between, the old
// frame's keypoints are not reused (the pair gives what a fresh pipeline with the new settings
// gives), and the stages that run on two threads give the same flow every time.
TEST(FlowPipeline, ChangedSiftSettingsDoNotReuseAFramesKeypoints) {
  const sf::SyntheticPair p = sf::generatePair(8, 0, cv::Size(320, 96));
  sf::PipelineOptions o = censusOptions();
  sf::FlowPipeline streaming(o);
  EXPECT_FALSE(streaming.push(p.image1, p.instance, p.K, true).has_value());
  o.background.sift_features = 60;
  streaming.setOptions(o);
  const auto r = streaming.push(p.image2, cv::Mat(), p.K, true);
  ASSERT_TRUE(r.has_value());
  sf::FlowPipeline fresh(o), again(o);
  const sf::PipelineResult a = fresh.process(toInput(p));
  const sf::PipelineResult b = again.process(toInput(p));
  EXPECT_EQ(cv::norm(r->flow.flow, a.flow.flow, cv::NORM_INF), 0.0);
  EXPECT_EQ(cv::norm(a.flow.flow, b.flow.flow, cv::NORM_INF), 0.0);
  ASSERT_EQ(a.objects.size(), b.objects.size());
  for (size_t i = 0; i < a.objects.size(); ++i) EXPECT_EQ(a.objects[i].F, b.objects[i].F);
  // With 8000 keypoints the background found other matches than with 60.
  sf::FlowPipeline many(censusOptions());
  EXPECT_NE(many.process(toInput(p)).objects[0].matches, a.objects[0].matches);
}

TEST(FlowPipeline, IdenticalFramesGiveZeroFlow) {
  const sf::SyntheticPair p = sf::generatePair(7, 0, cv::Size(320, 96));
  sf::FramePair in = toInput(p);
  in.image2 = p.image1;
  sf::FlowPipeline pipeline(censusOptions());
  const sf::PipelineResult r = pipeline.process(in);
  EXPECT_LT(cv::norm(cv::mean(r.flow.flow)), 0.25);
}

TEST(FlowPipeline, AnEgoMotionPriorReachesTheBackgroundOnlyWithIntrinsics) {
  const sf::SyntheticPair p = sf::generatePair(6, 0, cv::Size(320, 96));
  sf::FlowPipeline pipeline(censusOptions());
  sf::FramePair in = toInput(p);
  EXPECT_EQ(pipeline.process(in).ego_prior, sf::EgoPriorUse::kNone);
  in.ego_prior = p.ego;  // the true motion: a hypothesis or the fallback, never unused
  const sf::PipelineResult with = pipeline.process(in);
  EXPECT_NE(with.ego_prior, sf::EgoPriorUse::kNone) << with.objects[0].status_text;
  EXPECT_EQ(with.objects[0].status, "ok") << with.objects[0].status_text;
  // Its F would come from assumed intrinsics: not used.
  in.intrinsics_known = false;
  EXPECT_EQ(pipeline.process(in).ego_prior, sf::EgoPriorUse::kNone);
}

TEST(FlowPipeline, BadInputIsAClearError) {
  const sf::SyntheticPair p = sf::generatePair(8, 0, cv::Size(160, 48));
  sf::FlowPipeline pipeline(censusOptions());
  sf::FramePair in = toInput(p);
  in.instances1 = cv::Mat::zeros(10, 10, CV_16U);
  EXPECT_THROW(pipeline.process(in), sf::Error);
  in = toInput(p);
  in.image2 = cv::Mat::zeros(20, 20, CV_8UC3);
  EXPECT_THROW(pipeline.process(in), sf::Error);
  sf::PipelineOptions net;  // the network without a model file
  EXPECT_THROW(sf::FlowPipeline{net}, sf::Error);
  net.model_path = "/nonexistent/model.sfnet";
  EXPECT_THROW(sf::FlowPipeline{net}, sf::Error);
  sf::PipelineOptions bad_rule = censusOptions();
  bad_rule.object_scale_rules = {0.0, -0.5};
  EXPECT_THROW(sf::FlowPipeline{bad_rule}, sf::Error);
}

// With several scale rules every object (fallbacks too) says which rule it kept and what each
// cost; with one rule the objects run once and say nothing of it.
TEST(FlowPipeline, EachObjectReportsTheScaleRuleItKept) {
  const sf::DriveSequence drive(11, 2, cv::Size(320, 96));
  const sf::SyntheticPair p = drive.pair(0);
  ASSERT_GT(p.objects.size(), 0u);
  sf::PipelineOptions o = censusOptions();
  ASSERT_GT(o.object_scale_rules.size(), 1u);
  const auto count_chosen = [&](const sf::PipelineOptions& opts) {
    const sf::PipelineResult r = sf::FlowPipeline(opts).process(toInput(p));
    int chosen = 0, ok = 0, objects = 0;
    for (const sf::ObjectReport& rep : r.objects) {
      if (rep.instance_id == 0) continue;
      ++objects;
      ok += rep.status == "ok";
      chosen += rep.status_text.find("chosen by census cost") != std::string::npos;
    }
    EXPECT_GT(ok, 0);
    return std::make_pair(objects, chosen);
  };
  const auto [objects, chosen] = count_chosen(o);
  EXPECT_GT(objects, 0);
  EXPECT_EQ(chosen, objects);
  o.object_scale_rules = {0.0};
  EXPECT_EQ(count_chosen(o).second, 0);
}

TEST(FlowPipeline, ObjectRowEnvelopeNamesRoundTripAndBadOnesAreRejected) {
  for (const auto e : {sf::ObjectRowEnvelope::kOff, sf::ObjectRowEnvelope::kBackgroundF,
                       sf::ObjectRowEnvelope::kAll}) {
    EXPECT_EQ(sf::parseObjectRowEnvelope(sf::toString(e)), e);
  }
  EXPECT_EQ(sf::PipelineOptions().object_row_envelope, sf::ObjectRowEnvelope::kBackgroundF);
  EXPECT_THROW(sf::parseObjectRowEnvelope("envelope"), sf::Error);
}
