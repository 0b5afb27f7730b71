/* deformopt._native: the 4-row vector types and helpers of the translated kernels.

   A kernel's translation unit (deformopt._native.source) is: the generated #defines (its sizes and
   the check's row layout), this header, the statements casadi wrote for one row translated to
   v4d (block()), rows(), and for the check graphs check.c.  Compiled at run time with
   -mavx2 -mfma -ffp-contract=off -fno-math-errno; no fast-math. */
#ifndef DEFORMOPT_VEC4_H
#define DEFORMOPT_VEC4_H
#include <immintrin.h>
#include <math.h>
typedef double v4d __attribute__((vector_size(32)));
typedef long long v4i __attribute__((vector_size(32)));
extern v4d _ZGVdN4v_sin(v4d);
extern v4d _ZGVdN4v_cos(v4d);
extern v4d _ZGVdN4v_acos(v4d);
extern v4d _ZGVdN4vv_atan2(v4d, v4d);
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
