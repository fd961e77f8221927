#!/usr/bin/env bash
# Seeds fuzz/corpus/<target>/ with the real fixture files and small valid tables, so that the
# fuzzer starts from valid inputs. Run from the repository root:  bash fuzz/seed-corpus.sh
set -euo pipefail
fx="${GRAINFORCE_FIXTURES:-$(dirname "$0")/../../shared/fixtures}"
c="$(dirname "$0")/corpus"
mkdir -p "$c"/{grains,contacts,stress,boundaries,table,hexrd,imaged11,midas,strain_table,material}
cp "$fx"/hexrd/*.grains.out "$c/hexrd/"
cp "$fx"/imaged11/*.map "$c/imaged11/"
cp "$fx"/midas/GrainsSim.csv "$c/midas/"
printf 'grain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0,1\n3,0,1,0,2\n' > "$c/grains/valid.csv"
cp "$c/grains/valid.csv" "$c/table/valid.csv"
printf 'contact,grain_a,grain_b,x,y,z,nx,ny,nz,area,fx,fy,fz\n1,1,2,0.5,0,0,1,0,0,0.1,,,\n2,1,3,0,0.5,0,0,1,0,,,,\n3,3,top,0,1.5,0,0,1,0,,,,\n' > "$c/contacts/valid.csv"
printf 'grain,sxx,syy,szz,syz,sxz,sxy,std\n1,-1,-2,-3,0.1,0.2,0.3,0.01\n2,-1,0,0,0,0,0,\n' > "$c/stress/valid.csv"
printf '[[boundary]]\nname = "top"\nnormal = [0, 1, 0]\nsmooth = true\ntotal_force = [0, -1, 0]\narea = 4.0\n' > "$c/boundaries/valid.toml"
printf 'grain,x,y,z,exx,eyy,ezz,eyz,exz,exy,std\n1,0,0,0,1e-3,0,0,0,0,0,1e-5\n2,1,2,3,0,-1e-3,0,2e-4,0,0,\n' > "$c/strain_table/valid.csv"
printf '[material]\nmodel = "isotropic"\nyoungs_modulus = 70\npoisson_ratio = 0.25\nstress_unit = "GPa"\n' > "$c/material/isotropic.toml"
printf 'preset = "quartz"\ncrystal_frame = "fable"\nstrain_measure = "log"\n' > "$c/material/preset.toml"
