/* accum.cl: the accumulation buffer's whole-buffer operations, named after glAccum's.
 *
 * The passes themselves add into the buffer (accum_add in clbump.h, GL_ACCUM with
 * a weight) or store into it (GL_LOAD), and emboss_return (emboss.cl) is GL_RETURN;
 * clearing is the operation around them. */
#include "clbump.h"

/* glClear(GL_ACCUM_BUFFER_BIT) */
__kernel void accum_clear(__global float *acc, int n) {
    int i = get_global_id(0);
    if (i < n) acc[i] = 0.0f;
}
