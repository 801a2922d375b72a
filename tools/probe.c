// What one core of the machine delivers right now: FMA throughput from
// registers only (10 independent chains of 8-lane f32 FMAs, GFLOP/s) and
// streaming read bandwidth over a 64 MB buffer (GB/s), tab-separated.
// Used by tools/sample.sh to tell compute contention (a neighbour on the same
// physical core, or a lower clock) from memory contention.
//   gcc -O2 -o /tmp/probe tools/probe.c
#include <immintrin.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
static double now(){struct timespec t;clock_gettime(CLOCK_MONOTONIC,&t);return t.tv_sec+t.tv_nsec*1e-9;}
__attribute__((target("avx2,fma"))) static double fma_gflops(double secs){
  __m256 a[10]; __m256 b=_mm256_set1_ps(1.0000001f), c=_mm256_set1_ps(1e-7f);
  for(int i=0;i<10;i++) a[i]=_mm256_set1_ps((float)i);
  long iters=0; double t0=now(), t;
  do { for(int k=0;k<10000;k++){
      #pragma GCC unroll 10
      for(int i=0;i<10;i++) a[i]=_mm256_fmadd_ps(a[i],b,c);
    } iters+=10000; t=now(); } while(t-t0<secs);
  float s=0; for(int i=0;i<10;i++){float v[8];_mm256_storeu_ps(v,a[i]);s+=v[0];}
  if(s==12345.f) printf("x");
  return iters*10.0*16/(t-t0)/1e9;
}
static double bw(double secs){
  size_t n=(64<<20)/8; double *x=aligned_alloc(64,n*8); for(size_t i=0;i<n;i++)x[i]=i;
  double s=0,t0=now(),t; long bytes=0;
  do { for(size_t i=0;i<n;i+=8) s+=x[i]+x[i+1]+x[i+2]+x[i+3]+x[i+4]+x[i+5]+x[i+6]+x[i+7]; bytes+=n*8; t=now(); } while(t-t0<secs);
  if(s==1.0) printf("x"); free(x);
  return bytes/(t-t0)/1e9;
}
int main(){ printf("%.1f\t%.2f\n", fma_gflops(0.5), bw(0.7)); return 0; }
