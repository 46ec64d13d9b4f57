/* The proxy kernel's C interface to other extensions (tchi_web.devices._servo), through the
 * capsule "tchi_web.haptics._proxy._C_API", as CPython's own modules share theirs.
 *
 * Units: metres. A kernel is a tchi_web.haptics._proxy.Kernel built by MeshIndex.
 */
#ifndef TCHI_PROXY_API_H
#define TCHI_PROXY_API_H
#include <Python.h>
#include <stdint.h>

#define TCHI_PROXY_API_VERSION 1

typedef struct {
    int version;
    PyTypeObject *kernel_type;
    /* One tick of the proxy p towards x (Kernel.constrain): the goal and its faces (0-3). */
    void (*constrain)(PyObject *kernel, const double p[3], const double x[3], double goal[3],
                      int64_t faces[4], int *n_faces);
    /* The kernel's face_data (F, 12) and faces (F, 3), and F. */
    void (*arrays)(PyObject *kernel, const double **face_data, const int64_t **faces,
                   Py_ssize_t *n_faces);
} TchiProxyAPI;

#endif
