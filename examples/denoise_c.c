/*
 * Denoise frames held in memory from C, through include/lightspeed.h.
 *
 * The input is one raw float32 file of N frames of H x W pixels, each pixel a G-buffer
 * record of 12 floats: color RGB, albedo RGB, normal XYZ, glossy radiance RGB (the passes the
 * default model's features are made of) -- the layout an engine's own structs have, passed
 * with a 48-byte pixel stride and no copy by the caller. The output is N x H x W x 3 float32.
 *
 *   cargo build --release -p lightspeed-c
 *   cc -O2 -I capi/include examples/denoise_c.c -L target/release -llightspeed_c \
 *      -Wl,-rpath,target/release -o denoise_c
 *   ./denoise_c frames.f32 N H W denoised.f32 [model.onnx [runtime]]
 *
 * (tests/capi.rs writes frames.f32 from the committed sample and checks the output against
 * the CLI's.) Exit code 0 on success, 2 on bad input, 1 otherwise, with ls_last_error's
 * message on stderr.
 */
#include <stdio.h>
#include <stdlib.h>

#include "lightspeed.h"

enum { RECORD = 12 };

int main(int argc, char **argv) {
  if (argc < 6) {
    fprintf(stderr, "usage: %s frames.f32 N H W out.f32 [model [runtime]]\n", argv[0]);
    return 2;
  }
  size_t n = strtoul(argv[2], NULL, 10), h = strtoul(argv[3], NULL, 10),
         w = strtoul(argv[4], NULL, 10);
  size_t values = n * h * w * RECORD;
  float *frames = malloc(values * sizeof(float));
  float *out = malloc(n * h * w * 3 * sizeof(float));
  FILE *f = fopen(argv[1], "rb");
  if (!frames || !out || !f || fread(frames, sizeof(float), values, f) != values) {
    fprintf(stderr, "%s: cannot read %zu floats\n", argv[1], values);
    return 2;
  }
  fclose(f);

  LsDenoiser *d = ls_denoiser_new(argc > 6 ? argv[6] : NULL, argc > 7 ? argv[7] : NULL,
                                  NULL, 0);
  if (!d) {
    fprintf(stderr, "ls_denoiser_new: %s\n", ls_last_error());
    return 2;
  }
  char features[256];
  ls_denoiser_features(d, features, sizeof features);
  fprintf(stderr, "model features: %s\n", features);

  /* four passes interleaved in one buffer: the same strides, different offsets */
  const size_t px = RECORD * sizeof(float);
  LsImage color = {frames + 0, 3, px, 0, 0};
  LsImage albedo = {frames + 3, 3, px, 0, 0};
  LsImage normal = {frames + 6, 3, px, 0, 0};
  LsImage rough = {frames + 9, 3, px, 0, 0};
  LsImage output = {out, 3, 0, 0, 0};
  LsStatus s = ls_denoise(d, n, h, w, &color, &albedo, &normal, &rough, NULL, &output);
  if (s != LS_OK) {
    fprintf(stderr, "ls_denoise: %s\n", ls_last_error());
    ls_denoiser_free(d);
    return s == LS_ERROR_INVALID_ARGUMENT ? 2 : 1;
  }

  /* the error path: a model that needs albedo, called without it */
  s = ls_denoise(d, n, h, w, &color, NULL, &normal, &rough, NULL, &output);
  fprintf(stderr, "without albedo: status %d: %s\n", (int)s, ls_last_error());
  /* and with pixels that overlap (a stride under 3 floats) */
  LsImage overlapping = {frames, 3, 8, 0, 0};
  s = ls_denoise(d, n, h, w, &overlapping, &albedo, &normal, &rough, NULL, &output);
  fprintf(stderr, "overlapping pixels: status %d: %s\n", (int)s, ls_last_error());
  ls_denoiser_free(d);

  /* the denoised frames were written by the first call only: the failed ones left them */
  f = fopen(argv[5], "wb");
  if (!f || fwrite(out, sizeof(float), n * h * w * 3, f) != n * h * w * 3) {
    fprintf(stderr, "%s: cannot write\n", argv[5]);
    return 1;
  }
  fclose(f);
  printf("denoised %zu frames of %zux%zu into %s\n", n, h, w, argv[5]);
  return 0;
}
