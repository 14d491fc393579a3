/* The vector level this library was built for (kernels.h: SNN_ISA); native.py checks it against
   the level it asked for. */
#include "kernels.h"

int snn_isa(void) { return SNN_ISA; }
