# conda env create -f environment.yml && conda activate smlib
# Keep in step with pyproject.toml (tests/test_packaging.py checks it): the dependencies and the
# dev extra (test + notebooks). CPU only: conda-forge's pytorch-cpu metapackage pins pytorch to
# its CPU build (the pytorch-cpu feedstock's cpu_* builds), so no CUDA libraries come along.
name: smlib
channels:
  - conda-forge
dependencies:
  - python>=3.10
  - pip
  - pytorch-cpu>=2.1,<3
  - numpy>=1.24
  - scipy>=1.10
  - matplotlib>=3.7
  - pillow>=9.0
  - tqdm>=4.60
  - plotly>=5.18
  - imageio-ffmpeg>=0.4.9
  - pytest>=7.4
  - hypothesis>=6.80
  - setuptools>=64  # the wheel test builds the wheel offline
  - tomli>=2  # only imported on Python 3.10 (tomllib is in the standard library from 3.11)
  - jupyterlab>=4.0
  - nbval>=0.11
  - ipykernel>=6.25
  - nbformat>=5.9
  - nbconvert>=7.0
  - nbgrader>=0.9
  - ipywidgets>=8.0  # tqdm's notebook progress bars
  - pip:
      - bvhio>=1.5
      - -e .
