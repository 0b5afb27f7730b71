/* deformopt._native: a small CPython extension that calls the kernels (ctypes spends about as
   long per call as a small kernel runs, and as much again per ndarray getting its address, which
   the buffer protocol does in nanoseconds) and holds two small loops of the online path: the
   library query (nearest) and the one-segment deformation's products (deform).  Each has a numpy
   counterpart (library.Library._nearest, lte.SplineDeformer._deform) that tests compare it with.

   Compiled at run time with Python's headers; deformopt._native defines MODNAME (the module's
   name) and the refinement plan's offsets (PLAN_TJ, see check.c) before this file. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
typedef int (*check_fn)(long, const double*, const double*, double*, void*, const double*, long,
                        long, long, const double*, const double*, long, long, const double*, const double*, double*);
/* call_check(fn, K, ctrl, t, out, screen, ps, screen_on, m0, max_sub, plan, p, dof, threads, lim,
   nc, n_out, jl, info): fn, screen, ps, p are addresses; ctrl, t, plan, lim, jl C-contiguous
   float64 buffers (lim empty: a box torque limit), out and info writable ones */
static PyObject* call_check(PyObject* self, PyObject* const* args, Py_ssize_t nargs)
{
  if (nargs != 19) { PyErr_SetString(PyExc_TypeError, "call_check takes 19 arguments"); return NULL; }
  check_fn fn = (check_fn)PyLong_AsVoidPtr(args[0]);
  long K = PyLong_AsLong(args[1]);
  void* screen = PyLong_AsVoidPtr(args[5]);
  const double* ps = (const double*)PyLong_AsVoidPtr(args[6]);
  long screen_on = PyLong_AsLong(args[7]);
  long m0 = PyLong_AsLong(args[8]);
  long max_sub = PyLong_AsLong(args[9]);
  const double* p = (const double*)PyLong_AsVoidPtr(args[11]);
  long dof = PyLong_AsLong(args[12]);
  long threads = PyLong_AsLong(args[13]);
  long nc = PyLong_AsLong(args[15]);
  long n_out = PyLong_AsLong(args[16]);
  if (PyErr_Occurred()) return NULL;
  Py_buffer b[7];
  int flags[7] = {PyBUF_C_CONTIGUOUS, PyBUF_C_CONTIGUOUS, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE, PyBUF_C_CONTIGUOUS, PyBUF_C_CONTIGUOUS,
                  PyBUF_C_CONTIGUOUS, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE};
  int which[7] = {2, 3, 4, 10, 14, 17, 18};
  for (int k = 0; k < 7; ++k)
    if (PyObject_GetBuffer(args[which[k]], &b[k], flags[k]) < 0) { while (k--) PyBuffer_Release(&b[k]); return NULL; }
  int code = 2;  /* too short a buffer: refused, not read past */
  if (K > 0 && m0 > 0 && b[0].len >= (Py_ssize_t)(K * nc * sizeof(double)) && b[1].len >= (Py_ssize_t)((K + 1) * sizeof(double))
      && b[2].len >= (Py_ssize_t)(K * n_out * sizeof(double)) && b[3].len >= (Py_ssize_t)((PLAN_TJ(m0) + n_out) * sizeof(double))
      && (b[4].len == 0 || b[4].len >= (Py_ssize_t)(3 * dof * sizeof(double))) && b[5].len >= (Py_ssize_t)(3 * dof * sizeof(double))
      && b[6].len >= (Py_ssize_t)(2 * sizeof(double)))
    code = fn(K, (const double*)b[0].buf, (const double*)b[1].buf, (double*)b[2].buf, screen, ps, screen_on,
              m0, max_sub, (const double*)b[3].buf, p, dof, threads, b[4].len ? (const double*)b[4].buf : NULL,
              (const double*)b[5].buf, (double*)b[6].buf);
  for (int k = 0; k < 7; ++k) PyBuffer_Release(&b[k]);
  return PyLong_FromLong(code);
}
typedef void (*rows_t)(long, const double*, long, const double*, double*, long);
/* call_rows(fn, n, x, sx, p, y, sy): a kernel's rows() on addresses (ctypes takes ~3 us) */
static PyObject* call_rows(PyObject* self, PyObject* const* args, Py_ssize_t nargs)
{
  if (nargs != 7) { PyErr_SetString(PyExc_TypeError, "call_rows takes 7 arguments"); return NULL; }
  rows_t fn = (rows_t)PyLong_AsVoidPtr(args[0]);
  long n = PyLong_AsLong(args[1]);
  const double* x = (const double*)PyLong_AsVoidPtr(args[2]);
  long sx = PyLong_AsLong(args[3]);
  const double* p = (const double*)PyLong_AsVoidPtr(args[4]);
  double* y = (double*)PyLong_AsVoidPtr(args[5]);
  long sy = PyLong_AsLong(args[6]);
  if (PyErr_Occurred()) return NULL;
  fn(n, x, sx, p, y, sy);
  Py_RETURN_NONE;
}
/* nearest(table, idx, query, scale, k): the k rows of table (E x m) nearest to query / scale
   (m) in squared distance, ties in row order, as [(idx[row], distance), ...] (idx: E int64) */
static PyObject* nearest(PyObject* self, PyObject* const* args, Py_ssize_t nargs)
{
  if (nargs != 5) { PyErr_SetString(PyExc_TypeError, "nearest takes 5 arguments"); return NULL; }
  long k = PyLong_AsLong(args[4]);
  if (PyErr_Occurred()) return NULL;
  Py_buffer b[4];
  for (int i = 0; i < 4; ++i)
    if (PyObject_GetBuffer(args[i], &b[i], PyBUF_C_CONTIGUOUS) < 0) { while (i--) PyBuffer_Release(&b[i]); return NULL; }
  PyObject* result = NULL;
  long E = (long)(b[1].len / sizeof(long long)), m = (long)(b[2].len / sizeof(double));
  double* q = NULL; double* bd = NULL; long* bi = NULL;
  if (k < 1 || m < 1 || b[0].len != (Py_ssize_t)(E * m * sizeof(double)) || b[3].len != b[2].len) {
    PyErr_SetString(PyExc_ValueError, "nearest: inconsistent buffer sizes");
    goto out;
  }
  q = malloc(sizeof(double) * m); bd = malloc(sizeof(double) * (k + 1)); bi = malloc(sizeof(long) * (k + 1));
  if (!q || !bd || !bi) { PyErr_NoMemory(); goto out; }
  const double* t = (const double*)b[0].buf;
  const long long* idx = (const long long*)b[1].buf;
  for (long j = 0; j < m; ++j) q[j] = ((const double*)b[2].buf)[j] / ((const double*)b[3].buf)[j];
  long n = 0;
  for (long e = 0; e < E; ++e) {
    double d2 = 0.0;
    for (long j = 0; j < m; ++j) { double v = t[e * m + j] - q[j]; d2 += v * v; }
    if (n == k && !(d2 < bd[n - 1])) continue;  /* not nearer than the k-th (ties keep the earlier) */
    long at = n < k ? n : k - 1;
    while (at > 0 && d2 < bd[at - 1]) { bd[at] = bd[at - 1]; bi[at] = bi[at - 1]; --at; }
    bd[at] = d2; bi[at] = e;
    if (n < k) ++n;
  }
  result = PyList_New(n);
  for (long i = 0; result && i < n; ++i) {
    PyObject* pair = Py_BuildValue("(Ld)", idx[bi[i]], sqrt(bd[i]));
    if (!pair) { Py_CLEAR(result); break; }
    PyList_SET_ITEM(result, i, pair);
  }
out:
  free(q); free(bd); free(bi);
  for (int i = 0; i < 4; ++i) PyBuffer_Release(&b[i]);
  return result;
}
/* (r^T M)[d, c] for r (4 x dim) and M (4 x w), summed in row order */
static inline double rt_m(const double* r, long dim, long d, const double* M, long w, long c)
{
  double s = r[d] * M[c];
  for (long i = 1; i < 4; ++i) s += r[i * dim + d] * M[i * w + c];
  return s;
}
/* deform(r, der, pos, opt_pos, dd, online, ctrl): the one-segment deformation's products
   (lte.SplineDeformer._deform): r (4 x dim), der (4 x 6K), pos (4 x 4K), opt_pos (dim x 4 x K)
   -> dd (dim x 6K) = r^T der, online (2 x K) = sqrt(max over the 3 control points of the sum
   over dim of dd^2), ctrl (K x 4 x dim) = (r^T pos + opt_pos) per interval */
static PyObject* deform(PyObject* self, PyObject* const* args, Py_ssize_t nargs)
{
  if (nargs != 7) { PyErr_SetString(PyExc_TypeError, "deform takes 7 arguments"); return NULL; }
  Py_buffer b[7];
  for (int i = 0; i < 7; ++i)
    if (PyObject_GetBuffer(args[i], &b[i], i < 4 ? PyBUF_C_CONTIGUOUS : PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) { while (i--) PyBuffer_Release(&b[i]); return NULL; }
  long dim = (long)(b[0].len / sizeof(double)) / 4, K = (long)(b[5].len / sizeof(double)) / 2;
  int ok = dim > 0 && K > 0 && b[1].len == (Py_ssize_t)(4 * 6 * K * sizeof(double)) && b[2].len == (Py_ssize_t)(4 * 4 * K * sizeof(double))
           && b[3].len == (Py_ssize_t)(dim * 4 * K * sizeof(double)) && b[4].len == (Py_ssize_t)(dim * 6 * K * sizeof(double))
           && b[6].len == (Py_ssize_t)(K * 4 * dim * sizeof(double));
  if (ok) {
    const double *r = b[0].buf, *der = b[1].buf, *pos = b[2].buf, *opt = b[3].buf;
    double *dd = b[4].buf, *online = b[5].buf, *ctrl = b[6].buf;
    long w = 6 * K, v = 4 * K;
    for (long d = 0; d < dim; ++d)
      for (long c = 0; c < w; ++c) dd[d * w + c] = rt_m(r, dim, d, der, w, c);
    for (long a = 0; a < 2; ++a)
      for (long kk = 0; kk < K; ++kk) {
        double best = -INFINITY;
        for (long c = 0; c < 3; ++c) {
          long col = (3 * a + c) * K + kk;
          double s = dd[col] * dd[col];
          for (long d = 1; d < dim; ++d) s += dd[d * w + col] * dd[d * w + col];
          if (s > best || isnan(s)) best = s;
        }
        online[a * K + kk] = sqrt(best);
      }
    for (long d = 0; d < dim; ++d)
      for (long c = 0; c < v; ++c) {
        long j = c / K, kk = c % K;
        ctrl[(kk * 4 + j) * dim + d] = rt_m(r, dim, d, pos, v, c) + opt[d * v + c];
      }
  } else PyErr_SetString(PyExc_ValueError, "deform: inconsistent buffer sizes");
  for (int i = 0; i < 7; ++i) PyBuffer_Release(&b[i]);
  if (!ok) return NULL;
  Py_RETURN_NONE;
}
static PyMethodDef methods[] = {{"call_rows", (PyCFunction)(void(*)(void))call_rows, METH_FASTCALL, ""},
                                {"nearest", (PyCFunction)(void(*)(void))nearest, METH_FASTCALL, ""},
                                {"deform", (PyCFunction)(void(*)(void))deform, METH_FASTCALL, ""},
                                {"call_check", (PyCFunction)(void(*)(void))call_check, METH_FASTCALL, ""}, {NULL, NULL, 0, NULL}};
#define STR_(a) #a
#define STR(a) STR_(a)
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, STR(MODNAME), NULL, -1, methods};
PyMODINIT_FUNC CAT(PyInit_, MODNAME)(void) { return PyModule_Create(&module); }
