/*
 * Denoise the frames of one camera path from C, frame by frame, through include/lightspeed.h:
 * an LsSequence carries the state (a recurrent model is given the previous output warped into
 * each frame; a per-frame model's outputs are blended along the path).
 *
 * The input is one raw float32 file of N frames of H x W pixels, each pixel a G-buffer record
 * of 13 floats: color RGB, albedo RGB, normal XYZ, glossy radiance RGB, depth (planar); and a
 * file of N camera records of 17 floats: the 4x4 camera-to-world matrix, row-major (Blender's
 * matrix_world), then the horizontal field of view in degrees. The output is N x H x W x 3.
 *
 *   cargo build --release -p lightspeed-c
 *   cc -O2 -I capi/include examples/denoise_sequence_c.c -L target/release -llightspeed_c \
 *      -Wl,-rpath,target/release -o denoise_sequence_c
 *   ./denoise_sequence_c frames.f32 cameras.f32 N H W denoised.f32 [model.onnx]
 *
 * (tests/capi.rs writes both files from the committed sample of camera paths and checks the
 * output against `lightspeed denoise --sequence`.) Exit code 0 on success, 2 on bad input, 1
 * otherwise, with ls_last_error's message on stderr.
 */
#include <stdio.h>
#include <stdlib.h>

#include "lightspeed.h"

enum { RECORD = 13, CAMERA = 17 };

static int read_floats(const char *path, float *dst, size_t count) {
  FILE *f = fopen(path, "rb");
  size_t got = f ? fread(dst, sizeof(float), count, f) : 0;
  if (f) fclose(f);
  if (got != count) {
    fprintf(stderr, "%s: cannot read %zu floats\n", path, count);
    return 0;
  }
  return 1;
}

int main(int argc, char **argv) {
  if (argc < 7) {
    fprintf(stderr, "usage: %s frames.f32 cameras.f32 N H W out.f32 [model]\n", argv[0]);
    return 2;
  }
  size_t n = strtoul(argv[3], NULL, 10), h = strtoul(argv[4], NULL, 10),
         w = strtoul(argv[5], NULL, 10);
  size_t frame = h * w;
  float *frames = malloc(n * frame * RECORD * sizeof(float));
  float *cameras = malloc(n * CAMERA * sizeof(float));
  float *out = malloc(n * frame * 3 * sizeof(float));
  if (!frames || !cameras || !out || !read_floats(argv[1], frames, n * frame * RECORD) ||
      !read_floats(argv[2], cameras, n * CAMERA))
    return 2;

  LsDenoiser *d = ls_denoiser_new(argc > 7 ? argv[7] : NULL, NULL, NULL, 0);
  if (!d) {
    fprintf(stderr, "ls_denoiser_new: %s\n", ls_last_error());
    return 2;
  }
  LsSequence *seq = ls_sequence_new();
  const size_t px = RECORD * sizeof(float);
  for (size_t i = 0; i < n; i++) {
    float *rec = frames + i * frame * RECORD;
    LsImage color = {rec + 0, 3, px, 0, 0};
    LsImage albedo = {rec + 3, 3, px, 0, 0};
    LsImage normal = {rec + 6, 3, px, 0, 0};
    LsImage rough = {rec + 9, 3, px, 0, 0};
    LsImage depth = {rec + 12, 1, px, 0, 0};
    LsImage output = {out + i * frame * 3, 3, 0, 0, 0};
    const float *cam = cameras + i * CAMERA;
    LsStatus s = ls_sequence_denoise(seq, d, h, w, &color, &albedo, &normal, &rough, &depth,
                                     cam, cam[16], &output);
    if (s != LS_OK) {
      fprintf(stderr, "ls_sequence_denoise (frame %zu): %s\n", i, ls_last_error());
      ls_sequence_free(seq);
      ls_denoiser_free(d);
      return s == LS_ERROR_INVALID_ARGUMENT ? 2 : 1;
    }
  }
  /* the error path: a sequence needs depth */
  LsImage color = {frames, 3, px, 0, 0};
  LsImage spare = {out, 3, 0, 0, 0};
  LsStatus s = ls_sequence_denoise(seq, d, h, w, &color, NULL, NULL, NULL, NULL, cameras,
                                   cameras[16], &spare);
  fprintf(stderr, "without depth: status %d: %s\n", (int)s, ls_last_error());
  ls_sequence_free(seq);
  ls_denoiser_free(d);

  FILE *f = fopen(argv[6], "wb");
  if (!f || fwrite(out, sizeof(float), n * frame * 3, f) != n * frame * 3) {
    fprintf(stderr, "%s: cannot write\n", argv[6]);
    return 1;
  }
  fclose(f);
  printf("denoised %zu frames of %zux%zu along the path into %s\n", n, h, w, argv[6]);
  return 0;
}
