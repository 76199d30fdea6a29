#pragma once
// The pipeline's knobs as command-line options, shared by every tool that runs the pipeline
// (sf_run, benchmarks), and the location of the committed model.
#include <string>
#include <vector>

#include "semantic_flow/io/cli_args.h"
#include "semantic_flow/pipeline/flow_pipeline.h"

namespace semantic_flow {

// models/ of the source tree (compiled in), where the trained matcher is committed.
std::string defaultModelPath();

// Declares --model, --descriptor, --precision, --scale, --top-k, --aggregation-iterations,
// --aggregation-window, --confident-fraction, --match-stride, --p1, --p2, --ransac-threshold,
// --mask-erosion, --superpixel-size, --extrapolation-samples, --object-scales,
// --object-scale-rules, --object-min-threshold and the other stage options.
void addPipelineArguments(CliArgs& args);
// Reads them back (defaults = the paper's). Throws semantic_flow::Error on bad values.
PipelineOptions pipelineOptionsFromArguments(const CliArgs& args);

// PipelineOptions::object_scale_rules from comma-separated exponents in [0, 4] ("0,0.5,2"), for
// --object-scale-rules and the node's object_scale_rules. Throws Error on a bad or empty list.
std::vector<double> parseObjectScaleRules(const std::string& text);

}  // namespace semantic_flow
