#include <math.h>
#include <string.h>
#define casadi_real double
#define casadi_int long long int
#define EXPORT __attribute__((visibility("default")))
