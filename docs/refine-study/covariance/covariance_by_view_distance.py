# Diagonal floors whose variance grows as (view distance / 0.5 m)^p: held out block by block
# on the harder validation, and fitted there then checked on the plain validation (nearer views).
import json, numpy as np
CHI=12.5916
def load(h):
    d=[c for c in json.load(open(f'near-far/cases-hard{h}.json')) if c['kind']=='validation' and c['inliers']>=300 and c['first_inliers']>=50]
    return np.array([c['local'] for c in d]), np.array([c['view_m'] for c in d]), np.array([c['fold'] for c in d])
A=load('0.3'); B=load('0')
def w(V,p,dref=0.5): return (np.maximum(V,0.05)/dref)**p
def fitM(E,V,p): M=(E[:,:,None]*E[:,None,:]/w(V,p)[:,None,None]).mean(0); return np.diag(np.diag(M))
def cov(E,V,M,k,p):
    W=w(V,p); return np.mean([e@np.linalg.solve(M*k*wi,e)<CHI for e,wi in zip(E,W)])
for p in [0,0.5,1,1.5,2]:
    for k in [1.5,2,3]:
        M=fitM(A[0],A[1],p); 
        blocks=[]
        for f in range(5):
            Mf=fitM(A[0][A[2]!=f],A[1][A[2]!=f],p); blocks.append(cov(A[0][A[2]==f],A[1][A[2]==f],Mf,k,p))
        print(f'p {p} k {k}: held-out blocks 0.3 {[round(b*100) for b in blocks]}  fit 0.3 all -> at 0: {cov(B[0],B[1],M,k,p)*100:.1f}%')
