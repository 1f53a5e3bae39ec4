// The header compiles as C++ and the API works from C++: errors carry
// rlcnn's message, a window of the wrong kind is rejected with its reason,
// a normal window is localized.
#include <cmath>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include "rlcnn.h"

int main(int argc, char **argv) {
  if (argc != 2) return 2;
  std::printf("rlcnn %s\n", rlcnn_version());
  RlcnnLocalizer *localizer = nullptr;
  RlcnnOptions options = rlcnn_options_default();
  options.backend = RLCNN_BACKEND_CPU;
  if (rlcnn_localizer_new("/no/such/weights.safetensors", &options, &localizer) !=
          RLCNN_STATUS_BAD_INPUT ||
      localizer != nullptr ||
      std::string(rlcnn_last_error()).find("/no/such/weights.safetensors") ==
          std::string::npos) {
    std::printf("a missing file is not reported: %s\n", rlcnn_last_error());
    return 1;
  }
  options.backend = 42;
  RlcnnStatus status = rlcnn_localizer_new(argv[1], &options, &localizer);
  if (status != RLCNN_STATUS_INVALID_ARGUMENT) {
    std::printf("a bad backend is not refused: status %d, %s\n", (int)status, rlcnn_last_error());
    return 1;
  }
  std::printf("bad option: %s\n", rlcnn_last_error());
  options.backend = RLCNN_BACKEND_CPU;
  if (rlcnn_localizer_new(argv[1], &options, &localizer) != RLCNN_STATUS_OK) {
    std::printf("%s\n", rlcnn_last_error());
    return 1;
  }
  std::vector<float> windows(2 * RLCNN_WINDOW_VALUES);
  for (size_t i = 0; i < windows.size(); i++) windows[i] = 0.01f * std::sin(0.37f * i);
  windows[RLCNN_WINDOW_VALUES + 700] = NAN;  // window 1: sample 116, axis 4
  RlcnnResult results[2];
  if (rlcnn_localize(localizer, windows.data(), 2, results) != RLCNN_STATUS_OK) {
    std::printf("%s\n", rlcnn_last_error());
    return 1;
  }
  if (results[0].rejection != RLCNN_REJECTION_NONE || results[0].region < 0 ||
      results[0].region > 7 || results[1].rejection != RLCNN_REJECTION_NON_FINITE ||
      results[1].sample != 116 || results[1].axis != 4 || results[1].region != -1) {
    std::printf("unexpected results\n");
    return 1;
  }
  if (rlcnn_localize(nullptr, windows.data(), 1, results) != RLCNN_STATUS_INVALID_ARGUMENT) {
    std::printf("a NULL localizer is not refused\n");
    return 1;
  }
  std::printf("window 0: R%d p=%.3f; window 1 rejected at sample %llu axis %d\n",
              results[0].region + 1, results[0].p_region,
              (unsigned long long)results[1].sample, results[1].axis);
  rlcnn_localizer_free(localizer);
  return 0;
}
