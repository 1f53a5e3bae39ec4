/* A robot controller's use of rlcnn from C: load the weights once, feed the
 * IMU samples to a collision monitor as they arrive, print each collision's
 * region. Here the "IMU" is a recording in rlcnn's CSV layout
 * (t,ax,ay,az,gx,gy,gz), pushed 15 samples (10 ms at 1 500 Hz) at a time.
 *
 *   cc controller.c -I capi/include -L target/release -lrlcnn_c -o controller
 *   ./controller weights/rlcnn-case1.f16.safetensors weights/samples/p01-t000.csv
 *
 * Prints one line per collision: "collision at sample N: Rk p=P" (or the
 * reason there is no region), exits 0; an error prints rlcnn's message and
 * exits 1.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "rlcnn.h"

#define CHUNK 15
#define MAX_EVENTS 16

static void print_events(const RlcnnEvent *events, size_t n) {
  for (size_t i = 0; i < n; i++) {
    const RlcnnEvent *e = &events[i];
    if (e->localization_failed) {
      printf("collision at sample %llu: localization failed: %s\n",
             (unsigned long long)e->onset_sample, rlcnn_last_error());
    } else if (e->result.rejection != RLCNN_REJECTION_NONE) {
      printf("collision at sample %llu: rejected (%d)\n",
             (unsigned long long)e->onset_sample, (int)e->result.rejection);
    } else {
      printf("collision at sample %llu: R%d p=%.3f\n",
             (unsigned long long)e->onset_sample, e->result.region + 1,
             e->result.p_region);
    }
  }
}

static int fail(const char *what) {
  fprintf(stderr, "%s: %s\n", what, rlcnn_last_error());
  return 1;
}

int main(int argc, char **argv) {
  if (argc != 3) {
    fprintf(stderr, "usage: %s WEIGHTS RECORDING.csv\n", argv[0]);
    return 2;
  }
  FILE *csv = fopen(argv[2], "r");
  if (!csv) {
    perror(argv[2]);
    return 1;
  }
  RlcnnOptions options = rlcnn_options_default();
  options.backend = RLCNN_BACKEND_CPU;
  RlcnnLocalizer *localizer = NULL;
  if (rlcnn_localizer_new(argv[1], &options, &localizer) != RLCNN_STATUS_OK)
    return fail("loading the weights");
  RlcnnMonitor *monitor = NULL;
  /* Inline: each collision's event comes out of the push that completes its
   * window; a controller that must never wait passes 0 instead. */
  if (rlcnn_monitor_new(localizer, 1, &monitor) != RLCNN_STATUS_OK)
    return fail("starting the monitor");

  char line[512];
  float chunk[CHUNK * RLCNN_AXES];
  size_t filled = 0, written = 0;
  RlcnnEvent events[MAX_EVENTS];
  if (!fgets(line, sizeof line, csv)) /* the header row */
    return 1;
  while (fgets(line, sizeof line, csv)) {
    double t;
    float *s = &chunk[filled * RLCNN_AXES];
    if (sscanf(line, "%lf,%f,%f,%f,%f,%f,%f", &t, &s[0], &s[1], &s[2], &s[3],
               &s[4], &s[5]) != 7) {
      fprintf(stderr, "%s: a row is not t,ax,ay,az,gx,gy,gz: %s", argv[2], line);
      return 1;
    }
    if (++filled == CHUNK) {
      if (rlcnn_monitor_push(monitor, chunk, filled, events, MAX_EVENTS,
                             &written) != RLCNN_STATUS_OK)
        return fail("pushing samples");
      print_events(events, written);
      filled = 0;
    }
  }
  fclose(csv);
  if (rlcnn_monitor_push(monitor, chunk, filled, events, MAX_EVENTS, &written) !=
      RLCNN_STATUS_OK)
    return fail("pushing samples");
  print_events(events, written);
  /* The end of the stream: whatever is still being localized, and any
   * collision the end cut short (its event says so). Repeated until the
   * queue is drained. */
  do {
    if (rlcnn_monitor_finish(monitor, 10000, events, MAX_EVENTS, &written) !=
        RLCNN_STATUS_OK)
      return fail("finishing the stream");
    print_events(events, written);
  } while (written == MAX_EVENTS);

  rlcnn_monitor_free(monitor);
  rlcnn_localizer_free(localizer);
  return 0;
}
