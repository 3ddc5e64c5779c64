"""The notebooks' helpers: figures (plotting), slider demos (widgets), printed claims checked where they are
made (claims), the SymPy derivations of the error and its Jacobians (symbolic) and the outlier demo
(robust_demo). They load Matplotlib, ipywidgets or SymPy; they build on core, optimize and analysis.
"""
