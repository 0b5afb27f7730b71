/* deformopt._native: the 4-row vector types and helpers of the translated kernels.

   A kernel's translation unit (deformopt._native.source) is: the generated #defines (its sizes and
   the check's row layout, and VEC4_AVX2 in the AVX2 build), this header, the statements casadi wrote
   for one row translated to v4d (block()), rows(), and for the check graphs check.c.  No fast-math,
   no contraction (-ffp-contract=off -fno-math-errno).  Two builds of the same statements:
     VEC4_AVX2 defined  compiled with -mavx2 -mfma: sqrt/floor/ceil as AVX instructions, sin, cos,
                        acos, atan2 from glibc's libmvec (4 lanes per call; within 4 ulp of libm);
     otherwise          portable (any GCC or Clang target): the same vector arithmetic, which the
                        compiler lowers to the target's vectors or scalars, and sqrt/floor/ceil and
                        the transcendental functions lane by lane from the C library's libm. */
#ifndef DEFORMOPT_VEC4_H
#define DEFORMOPT_VEC4_H
#include <math.h>
typedef double v4d __attribute__((vector_size(32)));
typedef long long v4i __attribute__((vector_size(32)));
#ifdef VEC4_AVX2
#include <immintrin.h>
extern v4d _ZGVdN4v_sin(v4d);
extern v4d _ZGVdN4v_cos(v4d);
extern v4d _ZGVdN4v_acos(v4d);
extern v4d _ZGVdN4vv_atan2(v4d, v4d);
#define vsqrt(x) ((v4d)_mm256_sqrt_pd((__m256d)(x)))
#define vfloor(x) ((v4d)_mm256_floor_pd((__m256d)(x)))
#define vceil(x) ((v4d)_mm256_ceil_pd((__m256d)(x)))
#define vsin(x) _ZGVdN4v_sin(x)
#define vcos(x) _ZGVdN4v_cos(x)
#define vacos(x) _ZGVdN4v_acos(x)
#define vatan2(y, x) _ZGVdN4vv_atan2(y, x)
#else
#define VEC4_LANES(f, x) ((v4d){f((x)[0]), f((x)[1]), f((x)[2]), f((x)[3])})
static inline v4d vsqrt(v4d x) { return VEC4_LANES(sqrt, x); }
static inline v4d vfloor(v4d x) { return VEC4_LANES(floor, x); }
static inline v4d vceil(v4d x) { return VEC4_LANES(ceil, x); }
static inline v4d vsin(v4d x) { return VEC4_LANES(sin, x); }
static inline v4d vcos(v4d x) { return VEC4_LANES(cos, x); }
static inline v4d vacos(v4d x) { return VEC4_LANES(acos, x); }
static inline v4d vatan2(v4d y, v4d x) { return (v4d){atan2(y[0], x[0]), atan2(y[1], x[1]), atan2(y[2], x[2]), atan2(y[3], x[3])}; }
#endif
#define ZERO ((v4d){0., 0., 0., 0.})
#define ONE ((v4d){1., 1., 1., 1.})
#define B(s) (ZERO + (double)(s))
/* m is all ones in the lanes where the condition holds */
static inline v4d sel(v4i m, v4d a, v4d b) { return (v4d)(((v4i)a & m) | ((v4i)b & ~m)); }
/* C99 fmin/fmax: a NaN operand loses to a number */
static inline v4d vfmin(v4d x, v4d y) { return sel((x < y) | (y != y), x, y); }
static inline v4d vfmax(v4d x, v4d y) { return sel((x > y) | (y != y), x, y); }
static inline v4d vfabs(v4d x) { return (v4d)((v4i)x & ~(v4i)((v4d){-0., -0., -0., -0.})); }
#endif
