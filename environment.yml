# conda env create -f environment.yml && conda activate smlib
# Keep in step with pyproject.toml (tests/test_packaging.py checks it).
name: smlib
channels:
  - conda-forge
dependencies:
  - python>=3.10
  - pip
  - numpy>=1.24
  - scipy>=1.10
  - matplotlib>=3.7
  - pillow>=9.0
  - tqdm>=4.60
  - pooch>=1.7
  - pytest>=7.4
  - hypothesis>=6.80
  - nbval>=0.11
  - nbformat>=5.9
  - nbconvert>=7.0
  - ipykernel>=6.25
  - jupyterlab>=4.0
  - pip:
      - torch>=2.1,<3
      - bvhio>=1.5
      - -e .
